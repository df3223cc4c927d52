"""Data folder shipped inside the wheel as usoctl.constraints (no code here)."""
