"""Data folder shipped inside the wheel as usoctl.robots (no code here)."""
