"""The MuJoCo demo simulator: a 6-DoF arm picking the cube its instruction names."""

from plug_vla.sims.mujoco.env import MujocoPickEnv, MujocoPickEnvConfig

__all__ = ["MujocoPickEnvConfig", "MujocoPickEnv"]
