"""The robot adapter: SERL franka_server client, `RealFrankaEnv`, cameras, and `deploy`.

Imports nothing at package import; use the submodules (`client`, `cameras`, `real_env`, `deploy`).
Layering: imports only `symmgrid_mjx.robot`, `symmgrid_mjx.policy` and `symmgrid_mjx.fileio`; never the
simulator (`envs`, MuJoCo, MJX, Warp, brax), the learner or the fake robot (`symmgrid_mjx.fake_robot`,
which serves this adapter's protocol from a simulation).
"""
