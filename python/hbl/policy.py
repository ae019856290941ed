"""`hbl.Policy`: the greedy policy of a state-mode run (`hbl train`, `hbl replay-train`) acting
on state vectors from Python, so a network learnt offline from a dataset recorded from Python
(`hbl replay-train --alpha 1 --mode state --data DIR`, for a `gym:` dataset) is evaluated in
the environment it came from. The network runs in Rust (one forward pass per call)."""

from __future__ import annotations

import json
import os

import numpy as np

from . import _hbl


class Policy:
    """The greedy policy of the run in `run` (its last checkpoint; `best=True`: the network of
    its best evaluation, for runs that evaluated)."""

    def __init__(self, run: str | os.PathLike, best: bool = False):
        self.run = os.fspath(run)
        self._raw = _hbl.RawPolicy(self.run, best)
        self.spec = json.loads(self._raw.spec_json)

    def act(self, obs):
        """The greedy action index for one observation (an int), or for a batch of them (an
        `int64` array). An observation is flattened as the dataset stored it (`state_dim`
        values); for a `Discrete(n, start)` action space the environment's action is
        `start + index` (`action_values(index)` gives it for any space)."""
        d = self.spec["state_dim"]
        a = np.asarray(obs, dtype=np.float32)
        if a.size == d:
            return int(self._raw.act([a.ravel().tolist()])[0])
        if a.ndim < 2 or a.size % d != 0:
            raise ValueError(f"Policy.act: an observation of shape {a.shape}; the run's states have {d} values")
        return np.asarray(self._raw.act(a.reshape(len(a), d).tolist()), dtype=np.int64)

    def action_values(self, index: int) -> np.ndarray:
        """The executed action of action index `index`, one value per action dimension."""
        return np.asarray(self._raw.action_values(int(index)), dtype=np.float64)

    def __repr__(self) -> str:
        return f"<hbl.Policy {self.run}: {self.spec['name']}>"
