"""The robot adapter: SERL franka_server client, `RealFrankaEnv`, the simulated robot server, `deploy`.

Imports nothing heavy at package import; use the submodules (`client`, `cameras`, `real_env`,
`fake_robot`, `deploy`). Never imports the training stack beyond `symmgrid_mjx.policy`.
"""
