"""What the simulation and the real robot share, free of MuJoCo-MJX, Warp and brax: SERL's interface and
pose math (`serl`), the FR3's kinematics (`fr3`) and SERL's impedance control law (`controller`)."""
