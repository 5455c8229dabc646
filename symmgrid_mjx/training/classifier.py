"""The reward classifier's programs in the simulation: collect labelled frames, train, evaluate.

- `labelled_step`: jitted, one step of every world of a `BatchedEnv` under the scripted expert plus a per-world
  action noise (0 stays in the goal once there, large noise wanders: near misses and far states), with
  termination off so that a world keeps moving in and out of success; each frame is labelled with the
  task's privileged success. With a classifier it also returns the classifier's verdict on the same frames,
  computed on the device (`reward.classifier_success`, what training and the robot use).
- `collect`: rounds of labelled episodes until every class has its quota: positives (success frames, the
  demos' last frames among them), near misses (negatives within `NEAR_MISS_M` of the goal), other negatives.
- `train`: jitted chunks of `agents.classifier.train_steps` on the device-resident dataset (balanced batches,
  random shift), a held-out split checked as it goes, a progress bar and a flushed JSONL log.
- `evaluate`: precision, recall and the confusion matrix against the privileged success on fresh episodes'
  states, and a contact sheet of false positives and false negatives.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx import reward as rw
from symmgrid_mjx.agents import classifier as clf_lib
from symmgrid_mjx.envs import BatchedEnv, EnvConfig, get_task, make_env
from symmgrid_mjx.render import media

NOISE_LEVELS = (0.0, 0.0, 0.1, 0.2, 0.3, 0.5, 0.8, 2.0)  # per world, cycled; 2.0 is nearly uniform actions
NEAR_MISS_M = 0.03  # a negative this close to the goal (the task's `goal_distance`) is a near miss


def classifier_cameras(task: str) -> tuple[str, ...]:
    """The cameras the task's classifier reads: SERL's relocation classifier looks through the front camera, the
    others through the task's (wrist) cameras."""
    cams = get_task(task).params.cameras
    return ("front",) if "front" in cams else tuple(cams)


def noisy_expert_step(batched: BatchedEnv):
    """Pure (state, key) -> state: every world of `batched` one step under the scripted expert plus its world's
    action noise (`NOISE_LEVELS`, cycled over the worlds), termination off (an ended episode does not reset)."""
    rec = get_task(batched.env.config.task)
    n = batched.num_worlds
    noise = jnp.asarray([NOISE_LEVELS[i % len(NOISE_LEVELS)] for i in range(n)], jnp.float32)

    def step(state, key):
        k_act, k_noise, k_env = jax.random.split(key, 3)
        a = jax.vmap(lambda info, k: rec.expert(info, k, 0.0))(state.info, jax.random.split(k_act, n))
        a = jnp.clip(a + noise[:, None] * jax.random.normal(k_noise, a.shape), -1.0, 1.0)
        return batched.step_worlds(state.replace(done=jnp.zeros_like(state.done)), a, jax.random.split(k_env, n))

    return step


def make_labelled_step(batched: BatchedEnv, clf: rw.Classifier | None = None):
    """jit((state, key) -> (state, images, success, goal_distance, verdict)): see the module doc. `verdict` is
    the classifier's success (zeros without `clf`)."""
    n = batched.num_worlds
    cams = clf.spec.cameras if clf is not None else batched.env.cameras
    expert_step = noisy_expert_step(batched)

    def step(state, key):
        state = expert_step(state, key)
        images = {c: state.obs[c] for c in cams}
        verdict = rw.classifier_success(clf, images) if clf is not None else jnp.zeros(n, jnp.float32)
        return state, images, state.metrics["success"], state.metrics["goal_distance"], verdict

    return jax.jit(step, donate_argnums=0), jax.jit(lambda k: batched.reset_worlds(jax.random.split(k, n)))


def default_impl() -> str:
    """MuJoCo C physics on a CPU host (as the CPU training profile), MJX-Warp elsewhere; both render with Warp."""
    return "c" if jax.default_backend() == "cpu" else "warp"


def _episodes(batched: BatchedEnv, clf: rw.Classifier | None, seed: int, steps: int):
    """Yields, per step of every round of episodes (one per world), host arrays (images, success, distance,
    verdict); `round` and `t` say where."""
    step, reset = make_labelled_step(batched, clf)
    key = jax.random.PRNGKey(seed)
    r = 0
    while True:
        k_reset, k_steps = jax.random.split(jax.random.fold_in(key, r))
        state = reset(k_reset)
        for t in range(steps):
            state, images, succ, dist, verdict = step(state, jax.random.fold_in(k_steps, t))
            yield r, t, jax.device_get((images, succ, dist, verdict))
        r += 1


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    task: str = "peg_insert"
    image_size: int = 128
    per_class: int = 1000  # positives, and as many negatives (half of them near misses where there are enough)
    num_worlds: int = 32
    seed: int = 0
    max_rounds: int = 200

    def __post_init__(self) -> None:
        for name in ("image_size", "per_class", "num_worlds", "max_rounds"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} is invalid; allowed: a positive integer")


def labelled_env(task: str, image_size: int, num_worlds: int) -> BatchedEnv:
    """The env `collect` and `evaluate` step: the task's classifier cameras at `image_size`."""
    env_cfg = EnvConfig(task=task, image_size=image_size, cameras=classifier_cameras(task), impl=default_impl())
    return BatchedEnv(make_env(env_cfg, num_worlds))


def collect(cfg: CollectConfig, out: str | Path, progress: bool = True,
            batched: BatchedEnv | None = None) -> dict[str, Any]:
    """Labelled frames of the task's classifier cameras into the dataset folder `out` (see the module doc).
    `batched`: reuse a built `labelled_env` (its worlds win over `cfg.num_worlds`)."""
    from tqdm.auto import tqdm

    cams = classifier_cameras(cfg.task)
    batched = batched or labelled_env(cfg.task, cfg.image_size, cfg.num_worlds)
    steps = get_task(cfg.task).params.max_episode_steps
    rng = np.random.default_rng(cfg.seed)
    quota = {"positive": cfg.per_class, "near_miss": cfg.per_class // 2, "negative": cfg.per_class - cfg.per_class // 2}
    pools: dict[str, list] = {k: [] for k in quota}  # (frame dict) per class
    bar = tqdm(total=sum(quota.values()), desc="collect", disable=not progress)
    seen = {k: 0 for k in quota}
    rounds = 0
    for r, _, (images, succ, dist, _) in _episodes(batched, None, cfg.seed, steps):
        if r >= cfg.max_rounds:
            break
        rounds = r + 1
        klass = np.where(succ > 0, 0, np.where(dist < NEAR_MISS_M, 1, 2))
        for ci, name in enumerate(quota):
            idx = np.flatnonzero(klass == ci)
            seen[name] += idx.size
            for i in idx:  # reservoir sampling: every frame of the class equally likely to be kept
                frame = {c: images[c][i] for c in cams}
                if len(pools[name]) < quota[name]:
                    pools[name].append(frame)
                    bar.update(1)
                else:
                    j = rng.integers(seen[name])
                    if j < quota[name]:
                        pools[name][j] = frame
        if all(len(pools[k]) >= quota[k] for k in quota) and seen["positive"] >= 2 * quota["positive"]:
            break
    bar.close()
    if len(pools["positive"]) < cfg.per_class:
        raise RuntimeError(f"{len(pools['positive'])} of {cfg.per_class} positives in {rounds} rounds; allowed: "
                           f"--per-class at most what {cfg.max_rounds} rounds give")
    # Negatives: near misses first, the rest from the other negatives (or more near misses if those are short).
    short = quota["near_miss"] - len(pools["near_miss"])
    negatives = pools["near_miss"] + pools["negative"][: quota["negative"] + max(short, 0)]
    frames = pools["positive"] + negatives[: cfg.per_class]
    labels = np.r_[np.ones(len(pools["positive"]), np.uint8), np.zeros(len(negatives[: cfg.per_class]), np.uint8)]
    meta = {"task": cfg.task, "image_size": cfg.image_size, "cameras": list(cams), "source": "sim",
            "collect": dataclasses.asdict(cfg), "near_miss_m": NEAR_MISS_M, "noise_levels": list(NOISE_LEVELS),
            "near_misses": min(len(pools["near_miss"]), cfg.per_class), "rounds": rounds,
            "episodes": rounds * batched.num_worlds, "frames_seen": seen}
    part = 500
    for s in range(0, len(frames), part):
        chunk = frames[s:s + part]
        rw.save_dataset_part(out, {c: np.stack([f[c] for f in chunk]) for c in cams}, labels[s:s + part], meta)
    return {**meta, "frames": len(frames), "positives": int(labels.sum())}


@dataclasses.dataclass(frozen=True)
class TrainClassifierConfig:
    classifier: clf_lib.ClassifierConfig = dataclasses.field(default_factory=clf_lib.ClassifierConfig)
    steps: int = 2000
    batch_size: int = 64
    val_fraction: float = 0.2
    check_every: int = 250  # steps between held-out checks (and log lines)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "check_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} is invalid; allowed: a positive integer")
        if self.batch_size < 2:
            raise ValueError(f"batch_size={self.batch_size!r} is invalid; allowed: >= 2 (half positives, half "
                             "negatives)")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction!r} is invalid; allowed: in (0, 1)")


def split(labels: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) indices, stratified: each class split in the same proportion."""
    rng = np.random.default_rng(seed)
    tr, va = [], []
    for c in (0, 1):
        idx = rng.permutation(np.flatnonzero(labels == c))
        k = max(1, int(round(val_fraction * idx.size))) if idx.size > 1 else 0
        va.append(idx[:k])
        tr.append(idx[k:])
    return np.sort(np.concatenate(tr)), np.sort(np.concatenate(va))


def confusion(pred: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """Counts and rates of binary predictions against the truth (both in {0, 1})."""
    pred, truth = np.asarray(pred) > 0.5, np.asarray(truth) > 0.5
    tp, fp = int(np.sum(pred & truth)), int(np.sum(pred & ~truth))
    fn, tn = int(np.sum(~pred & truth)), int(np.sum(~pred & ~truth))
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn, "states": tp + fp + fn + tn,
            "precision": tp / (tp + fp) if tp + fp else float("nan"),
            "recall": tp / (tp + fn) if tp + fn else float("nan"),
            "accuracy": (tp + tn) / max(tp + fp + fn + tn, 1)}


_success = jax.jit(clf_lib.success, static_argnums=0)  # one compile per config and batch shape, across calls


def predict(clf: rw.Classifier, images: dict[str, np.ndarray], batch: int = 256) -> np.ndarray:
    """The classifier's success on host frames, in device batches (one compile per batch shape)."""
    n = len(next(iter(images.values())))
    out = []
    for s in range(0, n, batch):
        chunk = {c: images[c][s:s + batch] for c in clf.spec.cameras}
        pad = batch - len(chunk[clf.spec.cameras[0]])
        if pad:
            chunk = {c: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for c, v in chunk.items()}
        out.append(np.asarray(_success(clf.spec.config, clf.params, chunk))[: batch - pad])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def train(cfg: TrainClassifierConfig, data: str | Path, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Train on the dataset in `data`, check on its held-out split, save the classifier folder `out`."""
    from tqdm.auto import tqdm

    images, labels, meta = rw.load_dataset(data)
    cams = tuple(meta["cameras"])
    net = dataclasses.replace(cfg.classifier.network, image_keys=cams)
    ccfg = dataclasses.replace(cfg.classifier, network=net)
    tr, va = split(labels, cfg.val_fraction, cfg.seed)
    pos, neg = tr[labels[tr] == 1], tr[labels[tr] == 0]
    if pos.size == 0 or neg.size == 0:
        raise ValueError(f"--data {str(data)!r} has {pos.size} positive and {neg.size} negative training frames; "
                         "allowed: at least one of each")
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_train = jax.random.split(key)
    dev = {c: jnp.asarray(images[c]) for c in cams}
    params = clf_lib.init_classifier(ccfg, {c: dev[c][:2] for c in cams}, k_init)
    state = clf_lib.ClassifierTrainState.create(ccfg, params)
    chunk = min(cfg.check_every, cfg.steps)
    run = jax.jit(lambda st, k, n: clf_lib.train_steps(ccfg, st, dev, jnp.asarray(labels, jnp.float32),
                                                       jnp.asarray(pos), jnp.asarray(neg), k, n, cfg.batch_size),
                  static_argnums=2)
    spec = rw.ClassifierSpec(task=meta["task"], image_size=int(meta["image_size"]), config=ccfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "train_log.jsonl").open("w")
    bar = tqdm(total=cfg.steps, desc="classifier", disable=not progress)
    t0, done, last = time.perf_counter(), 0, {}
    try:
        while done < cfg.steps:
            n = min(chunk, cfg.steps - done)
            state, m = run(state, jax.random.fold_in(k_train, done), n)
            done += n
            val = confusion(predict(rw.Classifier(spec, state.params), {c: images[c][va] for c in cams}), labels[va])
            last = {"step": done, "wall_s": time.perf_counter() - t0, **{f"train_{k}": float(v) for k, v in m.items()},
                    **{f"val_{k}": v for k, v in val.items()}}
            log.write(json.dumps(last) + "\n")
            log.flush()
            bar.update(n)
            bar.set_postfix(loss=f"{last['train_loss']:.3f}", val_precision=f"{val['precision']:.3f}",
                            val_recall=f"{val['recall']:.3f}")
    finally:
        bar.close()
        log.close()
    extra = {"training": {**dataclasses.asdict(cfg), "classifier": ccfg.to_dict(), "data": str(data),
                          "train_frames": int(tr.size), "val_frames": int(va.size)}, "validation": last}
    rw.save_classifier(out, spec, jax.device_get(state.params), extra)
    return last


def evaluate(clf: rw.Classifier, episodes: int = 1000, num_worlds: int = 50, seed: int = 1,
             out: str | Path | None = None, progress: bool = True, keep: int = 8,
             batched: BatchedEnv | None = None) -> dict[str, Any]:
    """Precision, recall and the confusion matrix of `clf` against the privileged success on every state of
    `episodes` fresh episodes (the collection's policy mixture, other seeds), rounded up to whole rounds of
    `num_worlds`; overall and for near misses. `out`: a contact sheet of false positives and negatives.
    `batched`: reuse a built `labelled_env` of the classifier's task and size."""
    from tqdm.auto import tqdm

    spec = clf.spec
    batched = batched or labelled_env(spec.task, spec.image_size, num_worlds)
    num_worlds = batched.num_worlds
    steps = get_task(spec.task).params.max_episode_steps
    rounds = -(-episodes // num_worlds)
    pred, truth, near = [], [], []
    sheet: dict[str, list] = {"false_positive": [], "false_negative": []}
    bar = tqdm(total=rounds * steps, desc="classifier eval", disable=not progress)
    for r, _, (images, succ, dist, verdict) in _episodes(batched, clf, seed + 10_000, steps):
        if r >= rounds:
            break
        pred.append(verdict)
        truth.append(succ)
        near.append(dist < NEAR_MISS_M)
        errors = {"false_positive": (verdict > 0) & (succ < 1), "false_negative": (verdict < 1) & (succ > 0)}
        for name, mask in errors.items():
            for i in np.flatnonzero(mask)[: keep - len(sheet[name])]:
                sheet[name].append({c: images[c][i] for c in spec.cameras})
        bar.update(1)
    bar.close()
    pred, truth, near = np.concatenate(pred), np.concatenate(truth), np.concatenate(near)
    res = {"task": spec.task, "image_size": spec.image_size, "cameras": list(spec.cameras),
           "episodes": rounds * num_worlds, "steps_per_episode": steps, **confusion(pred, truth),
           "near_miss": confusion(pred[near | (truth > 0)], truth[near | (truth > 0)]),
           "positive_rate": float(np.mean(truth))}
    if out is not None:  # rows of 4 frames (every camera of each side by side): false positives, then negatives
        blank = np.zeros((spec.image_size,) * 2 + (3,), np.uint8)
        cols = [f"{i}/{c}" for i in range(4) for c in spec.cameras]
        rows = [{f"{i}/{c}": (sheet[name][r + i][c] if r + i < len(sheet[name]) else blank) for i in range(4)
                 for c in spec.cameras} for name in ("false_positive", "false_negative") for r in range(0, keep, 4)]
        res["contact_sheet"] = str(media.write_png(Path(out) / "errors.png", media.tile(rows, cols, min_side=64)))
        res["contact_sheet_rows"] = f"{keep // 4} rows of false positives, then {keep // 4} of false negatives"
    return res
