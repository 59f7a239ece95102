"""Every fact about each environment, one row each; config, data, envs and the backends read it.

Adding an environment is one row here plus its MuJoCo model. A row holds the Gymnasium v5 id and
XML, the dims, D4RL's reference scores (REF_MIN_SCORE / REF_MAX_SCORE of `d4rl/infos.py`),
REDQ's 'mbpo' target entropy (redq/algos/core.py mbpo_target_entropy_dict) and the constants of
the v5 env's constructor that the MJX port and the data tools need. Importing this module loads
no simulator.
"""
from __future__ import annotations

import dataclasses

from adaptive_q.envs.base import EnvSpec


@dataclasses.dataclass(frozen=True)
class EnvTask:
  """One Gymnasium v5 locomotion environment."""
  name: str
  gym_id: str
  obs_dim: int
  act_dim: int
  ref_min_score: float  # D4RL: random policy
  ref_max_score: float  # D4RL: expert policy
  redq_target_entropy: float
  xml: str
  xml_v2: str  # the XML the gym v2 env used (only walker2d differs)
  frame_skip: int
  ctrl_cost_weight: float
  reset_noise_scale: float
  gaussian_qvel_noise: bool  # cheetah: qvel = scale * N(0, 1); others U(-scale, scale)
  qvel_clip: float | None = None  # hopper / walker clip qvel to [-10, 10] in the observation
  healthy_reward: float = 0.0
  healthy_z_range: tuple[float, float] | None = None  # None: never terminates
  healthy_angle_range: tuple[float, float] = (-float("inf"), float("inf"))
  healthy_state_range: tuple[float, float] | None = None  # hopper checks state_vector()[2:]
  forward_reward_weight: float = 1.0
  max_episode_steps: int = 1000

  @property
  def spec(self) -> EnvSpec:
    return EnvSpec(self.name, self.obs_dim, self.act_dim, self.max_episode_steps)


ENVS = {
    "hopper": EnvTask(
        "hopper", gym_id="Hopper-v5", obs_dim=11, act_dim=3, ref_min_score=-20.272305,
        ref_max_score=3234.3, redq_target_entropy=-1.0, xml="hopper.xml", xml_v2="hopper.xml",
        frame_skip=4, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3, gaussian_qvel_noise=False,
        qvel_clip=10.0, healthy_reward=1.0, healthy_z_range=(0.7, float("inf")),
        healthy_angle_range=(-0.2, 0.2), healthy_state_range=(-100.0, 100.0)),
    "walker2d": EnvTask(
        "walker2d", gym_id="Walker2d-v5", obs_dim=17, act_dim=6, ref_min_score=1.629008,
        ref_max_score=4592.3, redq_target_entropy=-3.0, xml="walker2d_v5.xml",
        xml_v2="walker2d.xml", frame_skip=4, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
        gaussian_qvel_noise=False, qvel_clip=10.0, healthy_reward=1.0, healthy_z_range=(0.8, 2.0),
        healthy_angle_range=(-1.0, 1.0)),
    "halfcheetah": EnvTask(
        "halfcheetah", gym_id="HalfCheetah-v5", obs_dim=17, act_dim=6, ref_min_score=-280.178953,
        ref_max_score=12135.0, redq_target_entropy=-3.0, xml="half_cheetah.xml",
        xml_v2="half_cheetah.xml", frame_skip=5, ctrl_cost_weight=0.1, reset_noise_scale=0.1,
        gaussian_qvel_noise=True),
}
DATASET_KINDS = ("random", "medium", "medium_replay", "medium_expert", "expert")
# The offline tasks <env>_<kind>, each with its (env, kind).
TASKS = {f"{env}_{kind}": (env, kind) for env in ENVS for kind in DATASET_KINDS}


def env_task(name: str) -> EnvTask:
  """The row of env `name`, or a ValueError naming the valid choices."""
  if name not in ENVS:
    raise ValueError(f"unknown env {name!r}; valid names: {sorted(ENVS)}")
  return ENVS[name]
