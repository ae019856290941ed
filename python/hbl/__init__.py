"""hbl from Python: hbl's simulators as Gymnasium environments, and hbl's episode store as
pyarrow tables and numpy frames.

    import hbl
    env = hbl.make("needle:two-gates", obs="state")          # a gymnasium.Env
    obs, info = env.reset(seed=0)                              # episode 0 of `hbl env run --seed 0`
    envs = hbl.make_vec("needle:two-gates", num_envs=256)     # a gymnasium.vector.VectorEnv
    ds = hbl.Dataset("data/nm")                                # a dataset `hbl record` wrote
    ds.episodes(), ds.steps(0), ds.frames(0, "rgb", 0, 10)     # pyarrow, pyarrow, numpy
    for obs, action, reward, next_obs, terminated in ds.transitions(seed=0): ...
    rec = hbl.RecordEpisodes(gymnasium.make("CartPole-v1"), "data/cartpole")  # any env, recorded
    hbl.Dataset("data/cartpole").reshape("upright", lambda ep: -abs(ep.obs[1:, 2]))  # a reward version
    hbl.Policy("runs/cartpole").act(obs)  # a state run's greedy action (`hbl replay-train --alpha 1`)

The simulation and decoding run in Rust (the extension module ``hbl._hbl``, built from this
repository with maturin); this package only shapes their results for Gymnasium and numpy.
"""

from ._hbl import HblError, environments, episode_seed
from .dataset import Dataset, EpisodeSteps
from .env import HblEnv, _register, gym_id, make
from .policy import Policy
from .vector import HblVectorEnv, make_vec
from .writer import DatasetWriter, Episode, RecordEpisodes, spec_from_env

_register()

__all__ = [
    "Dataset",
    "DatasetWriter",
    "Episode",
    "EpisodeSteps",
    "HblEnv",
    "HblError",
    "HblVectorEnv",
    "Policy",
    "RecordEpisodes",
    "environments",
    "episode_seed",
    "gym_id",
    "make",
    "make_vec",
    "spec_from_env",
]
