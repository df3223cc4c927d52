<!-- KUKA LBR Med 14 R820 for MuJoCo / mink: same kinematics, limits and inertias as
     lbr_med14.urdf. The osteotome (handpiece, blade, tip site) is attached to the flange
     body at load time from the tool file (robots/osteotome.toml). -->
<mujoco model="lbr_med14">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0005" integrator="implicitfast"/>
  <default><joint damping="0.0" armature="0.0"/><geom contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/></default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.3 0.3 0.35 1"/>
    <body name="base_link" pos="0 0 0">
      <inertial pos="0 0 0.07875" mass="8.15" diaginertia="0.0298876 0.0298876 0.02608"/>
      <geom type="cylinder" size="0.08 0.07875" pos="0 0 0.07875" rgba="0.95 0.45 0.1 1"/>
      <body name="link_1" pos="0 0 0.1575">
        <joint name="A1" type="hinge" axis="0 0 1" range="-2.96705972839 2.96705972839"/>
        <inertial pos="0 0 0.10125" mass="5.59" diaginertia="0.0259498 0.0259498 0.0136955"/>
        <geom type="cylinder" size="0.07 0.10125" pos="0 0 0.10125"/>
        <body name="link_2" pos="0 0 0.2025">
          <joint name="A2" type="hinge" axis="0 1 0" range="-2.09439510239 2.09439510239"/>
          <inertial pos="0 0 0.10225" mass="6.01" diaginertia="0.0283072 0.0283072 0.0147245"/>
          <geom type="cylinder" size="0.07 0.10225" pos="0 0 0.10225"/>
          <body name="link_3" pos="0 0 0.2045">
            <joint name="A3" type="hinge" axis="0 0 1" range="-2.96705972839 2.96705972839"/>
            <inertial pos="0 0 0.10775" mass="3.66" diaginertia="0.0174583 0.0174583 0.006588"/>
            <geom type="cylinder" size="0.06 0.10775" pos="0 0 0.10775"/>
            <body name="link_4" pos="0 0 0.2155">
              <joint name="A4" type="hinge" axis="0 -1 0" range="-2.09439510239 2.09439510239"/>
              <inertial pos="0 0 0.09225" mass="4.36" diaginertia="0.016292 0.016292 0.007848"/>
              <geom type="cylinder" size="0.06 0.09225" pos="0 0 0.09225"/>
              <body name="link_5" pos="0 0 0.1845">
                <joint name="A5" type="hinge" axis="0 0 1" range="-2.96705972839 2.96705972839"/>
                <inertial pos="0 0 0.10775" mass="1.65" diaginertia="0.00763335 0.00763335 0.00249563"/>
                <geom type="cylinder" size="0.055 0.10775" pos="0 0 0.10775"/>
                <body name="link_6" pos="0 0 0.2155">
                  <joint name="A6" type="hinge" axis="0 1 0" range="-2.09439510239 2.09439510239"/>
                  <inertial pos="0 0 0.0405" mass="2.6" diaginertia="0.00304655 0.00304655 0.00325"/>
                  <geom type="cylinder" size="0.05 0.0405" pos="0 0 0.0405"/>
                  <body name="link_7" pos="0 0 0.081">
                    <joint name="A7" type="hinge" axis="0 0 1" range="-3.05432619099 3.05432619099"/>
                    <inertial pos="0 0 0.0225" mass="0.28" diaginertia="0.00015925 0.00015925 0.000224"/>
                    <geom type="cylinder" size="0.04 0.0225" pos="0 0 0.0225"/>
                    <body name="flange" pos="0 0 0.045">
                      <site name="flange" pos="0 0 0" size="0.005"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
