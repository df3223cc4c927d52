"""A ROS 2-style node skeleton around the cut controller (UNTESTED where rclpy is missing).

It subscribes to ``joint_states`` (``sensor_msgs/JointState``, positions [rad] in the robot's
joint order), steps :class:`usoctl.CutController` on every message and publishes the command on
``joint_command`` (``std_msgs/Float64MultiArray``). The envelope rehearsal runs before the node
subscribes. It was written against the rclpy API but never run here: rclpy is not installed on
the development machine or CI, where this script says so and exits 0. Run (with ROS 2 sourced):
``python examples/ros2_node.py [CONSTRAINT_SET.toml]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
except ImportError:  # no ROS 2 here
    rclpy = None

import usoctl


def make_node(cut: usoctl.Cut):  # pragma: no cover - needs rclpy
    """The node class (built only where rclpy exists)."""

    class CutNode(Node):
        def __init__(self) -> None:
            super().__init__("usoctl_cut")
            self.controller = cut.controller
            report = self.controller.preflight()
            if not report["passed"]:
                raise usoctl.PreflightRefused(report["refusal"], report)
            self.publisher = self.create_publisher(Float64MultiArray, "joint_command", 1)
            self.create_subscription(JointState, "joint_states", self.on_joints, 1)

        def on_joints(self, msg: JointState) -> None:
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            # The joints and their time; a robot that publishes its external joint torques
            # (not JointState.effort: the measured torque, gravity included) and its link
            # quality adds them (tau_ext=..., link=...): the force limit and the link checks
            # of usoctl run then apply here too.
            step = self.controller.update(usoctl.Measurement(msg.position, t))
            self.publisher.publish(Float64MultiArray(data=step.command.tolist()))
            if step.ended:
                self.get_logger().info(f"{step.status.name}: {step.message}")
                rclpy.shutdown()

    return CutNode()


def main() -> int:
    if rclpy is None:
        print("rclpy is not installed: the ROS 2 node example is skipped (untested here)")
        return 0
    plan = sys.argv[1] if len(sys.argv) > 1 else Path(__file__).with_name("short_cut.toml")
    cut = usoctl.Cut.from_plan(plan, tick_s=0.004)
    rclpy.init()
    node = make_node(cut)
    rclpy.spin(node)
    return 0


if __name__ == "__main__":
    sys.exit(main())
