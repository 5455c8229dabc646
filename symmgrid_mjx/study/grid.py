"""The K x width grid of a pre-study: its config, the regimes it runs in, and how its runs fill programs.

Owns `StudyConfig` (task, the K and W values, seeds, regime, how many runs share one program call),
`REGIMES` (dotted-path overrides of the training config) and the split of the grid's (K, W, seed) runs
into equal-sized programs. K and W are per-run data of one compiled program (`training.programs.Rows`), so
every program of a study is the same executable: only task, image size and network shapes compile anew.
Host-side Python only; nothing here is jitted.

The `robot` regime is the real robot's (docs in README, "The pre-study"): one world per run stepped at
SERL's 10 Hz; the SymmGrid authors' peg learner (lippyRobotics/fractalserl,
examples/async_peg_insert_drq/run_learner.sh: `critic_actor_ratio 8`, `max_steps 3501`, batch 256,
`replay_buffer_capacity 3_600_000`, 20 demos) made 3,501 learner steps of 8 critic updates (7 critic-only
+ 1 critic-and-actor, async_drq_randomized.py's learner loop) over the ~25 robot minutes (15,000 env
steps at 10 Hz, the actor's `max_steps 15000`) of a run: 28,008 / 15,000 = 1.87 critic updates per real
transition. Here that is 7 learner steps (56 critic updates) after every 30 env steps (1.867), the
policy fixed in between, as SERL's actor pulls new parameters every `steps_per_update` = 30 steps.
Evaluation every 500 learner steps as the paper = 500 * 30 / 7 = 2,143 env steps. The buffer counts
3.6M virtual entries (real = 3.6M / K^2: 4,938 at K = 27, first in first out); `--capacity-unit real`
is the alternative. The authors' encoder is an ImageNet-pretrained ResNet-10; no weights can be
downloaded here, so the project's conv encoder is trained from scratch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

REGIME_NAMES = ("robot", "throughput")

# Dotted-path overrides of the device profile (`training.config.PROFILES`); the user's flags override these.
REGIMES: dict[str, dict[str, Any]] = {
    "robot": {
        "run.num_worlds": 1, "env.image_size": 128, "run.batch_size": 256, "agent.critic_actor_ratio": 8,
        "run.steps_per_update": 30, "run.updates_per_iter": 56, "run.iters_per_call": 1,
        "run.online_capacity": 3_600_000, "run.capacity_unit": "virtual", "run.learning_starts": 1,
        "run.eval_every": 2143, "run.eval_episodes": 50, "run.env_steps": 10_000, "run.checkpoint_every": 1_000_000,
    },
    # Today's many-worlds setting (the device profile as it is: 64 worlds and 16 critic updates per step of
    # all of them on a GPU), run to the same env steps.
    "throughput": {"run.env_steps": 10_000, "run.eval_every": 1024, "run.checkpoint_every": 1_000_000},
}


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """One pre-study: every (K, width, seed) of `K` x `width` x `seeds` seeds from `seed`, in `regime`.

    parallel_runs: runs trained together in one program call (0: the whole grid at once); the grid is cut
    into equal programs (the last padded with repeats whose results are dropped), so one compile serves all.
    """

    task: str = "peg_insert"
    K: tuple[int, ...] = (1, 3, 9, 27)
    width: tuple[float, ...] = (0.1, 0.175, 0.3)
    seeds: int = 5
    seed: int = 0
    regime: str = "robot"
    parallel_runs: int = 0
    threshold: float = 0.9  # success rate for "steps to threshold"

    def __post_init__(self) -> None:
        ks, ws = tuple(self.K), tuple(self.width)
        if not ks:
            raise ValueError("--K is empty; allowed: one or more positive integers, e.g. --K 1,3,9,27")
        if not ws:
            raise ValueError("--width is empty; allowed: one or more widths in metres, e.g. --width 0.1,0.3")
        for k in ks:
            if isinstance(k, bool) or not isinstance(k, int) or k < 1:
                raise ValueError(f"--K value {k!r} is invalid; allowed: positive integers (1 = no augmentation)")
        for w in ws:
            if not isinstance(w, int | float) or isinstance(w, bool) or not (0.0 < float(w) < math.inf):
                raise ValueError(f"--width value {w!r} is invalid; allowed: widths > 0 in metres")
        if len(set(ks)) != len(ks) or len(set(ws)) != len(ws):
            raise ValueError(f"--K {list(ks)} / --width {list(ws)} repeat a value; allowed: distinct values")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"--seeds={self.seeds!r} is invalid; allowed: a positive integer")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--seed={self.seed!r} is invalid; allowed: a non-negative integer")
        if self.regime not in REGIME_NAMES:
            raise ValueError(f"--regime={self.regime!r} is invalid; allowed: {', '.join(REGIME_NAMES)}")
        if isinstance(self.parallel_runs, bool) or not isinstance(self.parallel_runs, int) or self.parallel_runs < 0:
            raise ValueError(f"--parallel-runs={self.parallel_runs!r} is invalid; allowed: 0 (all) or a positive "
                             "integer")
        if not 0.0 < float(self.threshold) <= 1.0:
            raise ValueError(f"--threshold={self.threshold!r} is invalid; allowed: 0 < threshold <= 1")
        object.__setattr__(self, "K", tuple(int(k) for k in ks))
        object.__setattr__(self, "width", tuple(float(w) for w in ws))

    def runs(self) -> list[tuple[int, float, int]]:
        """Every (K, width, seed) to train, seed-major, so the first programs already cover the whole grid.
        K = 1 (no copies) does not depend on W: it runs once per seed, at the first width, and is every
        width's baseline (`study.report` lists it under each)."""
        return [(k, w, s) for s in range(self.seed, self.seed + self.seeds) for w in self.width for k in self.K
                if k != 1 or w == self.width[0]]

    def programs(self) -> list[list[tuple[int, float, int]]]:
        """The runs cut into equal programs of at most `parallel_runs`; the last is padded with repeats of the
        first runs (`real_runs` says how many of each program's rows count)."""
        runs = self.runs()
        cap = self.parallel_runs or len(runs)
        n = -(-len(runs) // cap)
        size = -(-len(runs) // n)
        out = [runs[i * size:(i + 1) * size] for i in range(n)]
        out[-1] = out[-1] + runs[: size - len(out[-1])]
        return out

    def real_runs(self, program: int) -> int:
        """How many rows of program `program` are real runs (the rest pad the last program)."""
        size = len(self.programs()[0])
        return min(size, len(self.runs()) - program * size)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StudyConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"study fields {bad} are invalid; allowed: {sorted(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
