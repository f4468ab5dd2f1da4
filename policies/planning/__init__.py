"""From policy poses to the Panda: the MuJoCo model of ManiSkill's URDF, mink IK and the one
trajectory optimiser (docs/loop.md, docs/baselines.md). Imports nothing itself."""
