"""Render benchmarks/RESULTS.md from benchmarks/results/*.json (stdlib only: runs without jax).

    python benchmarks/report.py [--check] [--results DIR] [--out FILE]

One section per benchmark kind (the JSON's `benchmark`, else its file-name prefix), one table: a row per figure
with its device, date (and commit), the same-run baseline and the command; a JSON's `figures` are embedded.
--check: exit 1 if FILE differs from what would be written, or DIR holds more than MAX_FILES (40) files."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
MAX_FILES = 40
Doc = dict[str, Any]
Rows = list[list[Any]]


def num(v: Any) -> str:
    """A figure as printed: thousands separators, about 3 significant digits."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if not isinstance(v, float):
        return str(v)
    if v == 0 or not math.isfinite(v):
        return "0" if v == 0 else str(v)
    a = abs(v)
    return (f"{v:,.0f}" if a >= 100 else f"{v:.1f}" if a >= 10 else f"{v:.2f}" if a >= 1 else f"{v:.3g}")


def times(v: float | None, what: str) -> str:
    return "-" if v is None else f"{num(float(v))}x vs {what}"


def _speedups(r: Doc) -> str:
    """A row's recorded ratios (`ratio_vs_x`, `speedup_vs_x`, `step_speedup_vs_x`, ...), or `baseline`."""
    if r.get("baseline") is True or str(r.get("impl", "")).startswith("mujoco-cpu"):
        return "baseline"
    names = {"cpu_mujoco": "MuJoCo CPU, 1 world", "auto_python": "loop python", "unculled": "cull off"}
    out = [times(v, (k.split("_vs_")[0].replace("speedup", "").replace("ratio", "").replace("_", " ").strip()
                     + " " + names.get(k.split("_vs_")[1], k.split("_vs_")[1].replace("_", " "))).strip())
           for k, v in r.items() if "_vs_" in k and isinstance(v, (int, float)) and not k.endswith("_first")]
    return "; ".join(out) or "-"


def env_throughput(d: Doc) -> Rows:
    rows = []
    for r in d.get("rows", []):
        setting = ([r["task"]] if r.get("task", "peg_insert") != "peg_insert" else []) + (
            [f"loop {r['loop']}"] if "loop" in r else []) + (
            [f"{r['contacts_per_world']:.2g} contacts/world"] if r.get("contacts_per_world") is not None else [])
        cams = f"{r.get('cameras', 0)} x {r.get('resolution')}^2" if r.get("cameras") else "0"
        fig = num(r["env_steps_per_s"]) if "env_steps_per_s" in r else str(r.get("error", "not run"))
        rows.append([r.get("impl"), ", ".join(setting) or "-", num(r.get("nworld")), cams, fig,
                     num(r.get("step_ms")), num(r.get("render_ms")), num(r.get("compile_s")), _speedups(r)])
    return rows


def profile_env(d: Doc) -> Rows:
    others = {k: v for k, v in d.items() if k.startswith(("baseline_", "variant_")) and isinstance(v, dict)}
    rows = []
    for name, p in d.get("parts", {}).items():
        base = "; ".join(f"{k.replace('_', ' ')}: {num(v[name].get('ms'))} ms" for k, v in others.items() if name in v)
        rows.append([name, f"{num(d.get('nworld'))} x {d.get('resolution')}^2", num(p.get("ms")),
                     num(p.get("env_steps_per_s")), base or "-"])
    return rows


def physics_stability(d: Doc) -> Rows:
    rows = []
    for r in d.get("rows", []):
        setting = f"{r.get('physics_dt')}x{r.get('substeps')}"
        rms = "-" if "tcp_rms_vs_ref_mm" not in r else f"{num(r['tcp_rms_vs_ref_mm'])} / {num(r['tcp_max_vs_ref_mm'])}"
        jitter = r.get("jitter_hold_mm_mean")
        rows.append([f"{1e3 * r['physics_dt']:g} ms x {r.get('substeps')}", num(r.get("success_rate")),
                     f"{num(r.get('force_insert_max_N'))} / {num(r.get('force_insert_mean_N'))}",
                     num(None if jitter is None else 1e3 * jitter), rms, num(r.get("any_nan")),
                     num(r.get("env_steps_per_s")),
                     "reference" if setting == d.get("reference") else f"vs reference {d.get('reference')}"])
    return rows


def wrist_visibility(d: Doc) -> Rows:
    rows = [[cam, f"{c.get('poses_with_arm')} of {d.get('poses')}", num(c.get("max_arm_pixels")),
             ", ".join(c.get("bodies", [])) or "-", "-"] for cam, c in d.get("cameras", {}).items()]
    c = d.get("culling")
    if c:
        rows.append([f"culled geoms ({', '.join(c.get('task_cameras', []))})",
                     f"guard holds in {c.get('poses_guard_holds')} of {d.get('poses')}",
                     num(c.get("culled_pixels_where_guard_holds")), ", ".join(c.get("culled_geoms", [])), "-"])
    return rows


def homography_fidelity(d: Doc) -> Rows:
    return [[r.get("K"), num(r.get("W")), num(r.get("mae_all")), num(r.get("psnr_all")), num(r.get("mae_plane")),
             num(r.get("psnr_plane")), num(r.get("mae_offplane")), num(r.get("border_replicate_frac")),
             "rendered truth"] for r in d.get("rows", [])]


def homography_fidelity_relocation(d: Doc) -> Rows:
    return [[r.get("K"), num(r.get("W")), f"{r.get('copies')} x {r.get('states')}", num(r.get("mae_all")),
             num(r.get("mae_ball")), num(r.get("mae_trays")), num(r.get("mae_plane")), num(r.get("mae_table")),
             num(r.get("mae_arm")), num(r.get("border_replicate_frac")), num(r.get("objects_border_frac")),
             "rendered truth"] for r in d.get("rows", [])]


def buffer_turnover(d: Doc) -> Rows:
    """The relocation JSON's buffer turnover: virtual capacity per K; real capacity (the same for every K) at the
    largest K only. Baseline: K = 1 of the same unit, stream and policy."""
    t = d.get("buffer_turnover") or {}
    rows_in = [r for r in t.get("rows", []) if r.get("received")]
    k_max = max((r["K"] for r in rows_in), default=None)
    base = {(r["capacity_unit"], r["stream"], r["policy"]): r for r in rows_in if r["K"] == 1}
    rows = []
    for r in rows_in:
        if r["capacity_unit"] == "real" and r["K"] != k_max:
            continue
        b = base.get((r["capacity_unit"], r["stream"], r["policy"]))
        ref = "baseline" if r["K"] == 1 or b is None else (
            f"K=1: {num(b['evicted_frac'])} evicted, mean age {num(b['mean_age_steps'])}")
        share = t.get("streams", {}).get(r["stream"], {}).get("share_of_steps", {}).get(r["policy"])
        rows.append([r["capacity_unit"], f"{r['stream'].replace('_', ' ')} ({r['policy']}: {num(share)} of steps)",
                     r["K"] if r["capacity_unit"] == "virtual" else f"{r['K']} (any K)", num(r["real_capacity"]),
                     num(r["received"]), num(r["evicted_frac"]), num(r["mean_age_steps"]),
                     num(r["oldest_age_steps"]), ref])
    return rows


def _lowering(r: Doc) -> str:
    """The conv lowering, and "unrolled" where the update loop was written out (XLA:CPU with lax.conv)."""
    return str(r.get("conv_lowering", "-")) + (" unrolled" if r.get("update_loop") == "unroll" else "")


def learner_throughput(d: Doc) -> Rows:
    groups: dict[tuple, Doc] = {}
    for r in d.get("rows", []):  # the baseline: the row marked so, else the first of its (res, dtype, batch, U)
        g = (r.get("resolution"), r.get("dtype"), r.get("batch"), r.get("utd"))
        if r.get("baseline") is True or g not in groups:
            groups[g] = r
    rows = []
    for r in d.get("rows", []):
        b = groups[(r.get("resolution"), r.get("dtype"), r.get("batch"), r.get("utd"))]
        label = ", ".join([str(b[k]) for k in ("trunk", "mode") if k in b] + [_lowering(b)])
        cell = ("baseline" if b is r else
                f"{times(r['updates_per_s'] / b['updates_per_s'], label)} ({num(b['updates_per_s'])})")
        rows.append([f"{r.get('resolution')}^2", r.get("dtype"), r.get("batch"), r.get("utd"), r.get("trunk", "-"),
                     r.get("mode"), _lowering(r), num(r.get("updates_per_s")), cell])
    return rows


def profile_update(d: Doc) -> Rows:
    gpu = next((v for k, v in d.get("processes", {}).items() if "GPU" in k), {})
    top = []
    for t in gpu.get("top", [])[:3]:
        name = t["name"].removeprefix("void ").split("<")[0].split("(")[0].strip()
        top.append(f"`{name[:40]}` {100 * t['share']:.0f}%")
    ms = gpu.get("us_per_critic_update")
    return [[f"{d.get('res')}^2", d.get("dtype"), d.get("batch"), d.get("utd"), d.get("agent_overrides") or "-",
             num(d.get("untraced_critic_updates_per_s")), num(None if ms is None else ms / 1e3),
             "; ".join(top) or "-", "none (a profile)"]]


def robot_latency(d: Doc) -> Rows:
    return [[r.get("op"), num(r.get("p50_ms")), num(r.get("p95_ms")), num(r.get("p99_ms")), num(r.get("max_ms")),
             f"p99 = {num(r.get('p99_fraction_of_period'))} of the {num(d.get('period_ms'))} ms period"]
            for r in d.get("rows", [])]


def buffer_throughput(d: Doc) -> Rows:
    x, setting = d.get("extras", {}), f"K {d.get('K')}, W {d.get('width')}, batch {d.get('batch')}"
    base, rel, bas = x.get("baseline", {}), x.get("ours_relative", {}), x.get("ours_base_frame_precomputed_H", {})
    return [["host NumPy + cv2.remap", setting, num(d.get("baseline_per_s")), num(base.get("ms_per_batch")),
             "baseline"],
            ["ours, frame relative", setting, num(d.get("ours_per_s")), num(rel.get("ms_per_batch")),
             times(d.get("ratio"), "host NumPy + cv2.remap")],
            ["ours, frame base (precomputed H)", setting, num(bas.get("per_s")), num(bas.get("ms_per_batch")),
             times(x.get("ratio_base_frame"), "host NumPy + cv2.remap")]]


def train_breakdown(d: Doc) -> Rows:
    rows = d.get("rows", [])
    return [[r.get("seeds"), f"{r.get('num_worlds')} x {r.get('image_size')}^2", num(r.get("train_ms")),
             num(r.get("collect_ms")), num(r.get("updates_ms")), num(r.get("per_seed_update_ms")),
             num(None if r.get("eval_ms") is None else r["eval_ms"] / 1e3),
             "baseline" if r is rows[0] else times(r.get("per_seed_update_vs_first"), f"{rows[0].get('seeds')} seed")]
            for r in rows]


def _pm(r: Doc, key: str, sem: bool = True) -> str:
    """The row's mean of `key`, with its SEM unless `sem` is False (one seed)."""
    m, e = r.get(f"{key}_mean"), r.get(f"{key}_sem")
    return "-" if m is None else f"{num(float(m))} +- {num(float(e or 0.0))}" if sem else num(float(m))


def prestudy(d: Doc) -> Rows:
    """One row per (K, W) of a pre-study, then the paper's figures beside ours."""
    rows = []
    for r in d.get("grid", []):
        reached = f"{r.get('n_reached', 0)}/{r.get('n_seeds')}"
        ratio = "baseline" if r["K"] == 1 else (
            "-" if r.get("nauc_ratio") is None else
            f"nAUC ratio vs K=1 {r['nauc_ratio']:.2f} [{r['nauc_ratio_lo']:.2f}, {r['nauc_ratio_hi']:.2f}]; paper form "
            f"{num(r.get('nauc_paper_ratio'))}")
        rows.append([f"{d.get('task')}, {d.get('regime')}", r["K"], r["width"],
                     f"{r.get('n_seeds')} seeds, {d.get('env_steps'):,} steps",
                     f"{_pm(r, 'steps_to_threshold')} ({reached})", _pm(r, "robot_minutes_to_threshold"),
                     _pm(r, "wallclock_to_threshold_s"),
                     _pm(r, "nauc_standard"), num(r.get("nauc_paper")), _pm(r, "final_success"), ratio])
    paper = d.get("paper")
    if isinstance(paper, list):  # the paper's SERL / SymmGrid figures and ratio beside ours (K=1 / K=paper's)
        for c in paper:
            ours = [v for k, v in c.items() if k.startswith("ours_K") and k != "ours_K1"]
            rows.append(["paper vs ours", "-", "-", c["quantity"],
                         f"paper {num(c.get('paper_serl'))} / {num(c.get('paper_symmgrid'))}",
                         f"ratio {num(c.get('paper_ratio'))}",
                         f"ours {num(c.get('ours_K1'))} / {num(ours[0] if ours else None)}",
                         f"ratio {num(c.get('ours_ratio'))}", c.get("ours_note") or "-", "-", "-"])
    planned = d.get("runs_planned", d.get("runs"))
    runs = f"{d.get('runs')} runs" + ("" if planned == d.get("runs") else f" of {planned} planned (cut short)")
    rows.append(["wall-clock", "-", "-", runs, f"{num(d.get('wallclock_s'))} s (compile included)",
                 "-", "-", "-", "-", "-", "-"])
    return rows


def train_run(d: Doc) -> Rows:
    """One row per (K, W) of `train` runs; the baseline is K = 1's nAUC where a K = 1 run is given, else the
    untrained policy (each run's first eval, at 0 env steps)."""
    rows = []
    first = [c["success"][0] for c in d.get("curves", []) if c.get("success")]
    profile = sorted({(c.get("run") or {}).get("profile") for c in d.get("run_configs", {}).values()} - {None})
    for r in d.get("grid", []):
        sem = r.get("n_seeds") != 1
        base = ("baseline" if r["K"] == 1 else
                f"nAUC ratio vs K=1 {num(r.get('nauc_ratio'))} [{num(r.get('nauc_ratio_lo'))}, "
                f"{num(r.get('nauc_ratio_hi'))}]" if r.get("nauc_ratio") is not None else
                f"untrained policy (eval at 0 env steps): {num(max(first)) if first else '-'}")
        rows.append([f"{d.get('task')}, {'/'.join(profile) or '-'} profile", r["K"], r["width"], r.get("n_seeds"),
                     f"{_pm(r, 'steps_to_threshold', sem)} ({r.get('n_reached', 0)}/{r.get('n_seeds')})",
                     *(_pm(r, k, sem) for k in ("wallclock_to_threshold_s", "robot_minutes_to_threshold",
                                                "nauc_standard", "final_success")),
                     num(max(d.get("run_wall_s", {}).values(), default=None)), base])
    return rows


def controller_rate(d: Doc) -> Rows:
    """The 5 ms controller against SERL's 1 kHz on the same scripted motions."""
    rows = []
    for name, m in d.get("scripts", {}).items():
        succ = (f"{num(m.get('success_rate_5ms'))} / {num(m.get('success_rate_1ms'))}"
                if "success_rate_5ms" in m else "-")
        after = (f"; after touchdown {num(m['force_diff_rms_N_after_touchdown'])} / "
                 f"{num(m['force_diff_max_N_after_touchdown'])}" if "force_diff_rms_N_after_touchdown" in m else "")
        rows.append([name, d.get("steps", {}).get(name, "-"),
                     f"{num(m.get('tcp_diff_rms_mm'))} / {num(m.get('tcp_diff_max_mm'))}",
                     f"{num(m.get('force_diff_rms_N'))} / {num(m.get('force_diff_max_N'))}{after}", succ,
                     f"{num(m.get('policy_steps_per_s_5ms'))} / {num(m.get('policy_steps_per_s_1ms'))}",
                     d.get("reference", "1 ms")])
    return rows


def reward_classifier(d: Doc) -> Rows:
    """The classifier against the privileged success: every state, then positives + near misses only."""
    h, w = d.get("held_out", {}), d.get("wallclock", {})
    rows = []
    for name, m in (("all states", d), ("positives + near misses", d.get("near_miss", {}))):
        c = m.get("confusion", m)
        first = name == "all states"
        states = sum(int(c.get(k, 0)) for k in ("tp", "fp", "fn", "tn"))
        held = f"{num(h.get('val_precision'))} / {num(h.get('val_recall'))} ({h.get('val_states')} frames)"
        stages = " / ".join(num(w.get(k)) for k in ("collect_s", "train_s", "eval_s"))
        rows.append([d.get("task"), f"{d.get('image_size')}^2 {'+'.join(d.get('cameras', []))}", name,
                     f"{d.get('episodes'):,} ({num(states)})", f"{m.get('precision', float('nan')):.4f}",
                     f"{m.get('recall', float('nan')):.4f}",
                     f"{c.get('tp')}/{c.get('fp')}/{c.get('fn')}/{c.get('tn')}", held if first else "-",
                     stages if first else "-", "privileged success (truth)"])
    return rows


def classifier_training(d: Doc) -> Rows:
    """Per reward and seed, then the mean +- SEM of each reward against the privileged run."""
    rows, summ = [], d.get("summary", {})
    base = summ.get("privileged", {}).get("nauc_mean_sem", [None])[0]
    for reward, seeds in d.get("runs", {}).items():
        for s in seeds:
            steps = s.get("steps_to_90")
            rows.append([reward, f"K={d.get('K')} W={d.get('width')}", s.get("seed"),
                         "not reached" if steps is None else num(steps), num(s.get("wallclock_to_90_s")),
                         num(s.get("nauc")), num(s.get("final_eval_success")), num(s.get("false_positives")), "-"])
        m = summ.get(reward, {})
        nauc = m.get("nauc_mean_sem", [None, None])
        rows.append([reward, "-", "mean +- SEM", f"reached {m.get('reached_90')}/{len(seeds)}", "-",
                     "-" if nauc[0] is None else f"{nauc[0]:.3f} +- {nauc[1]:.3f}", "-",
                     num(m.get("false_positives")), "baseline" if reward == "privileged" or not base else
                     f"nAUC ratio vs privileged {nauc[0] / base:.2f}"])
    return rows


def wrist_translation(d: Doc) -> Rows:
    """Per task, mode and camera: how far a wrist image of the translated scene is from the untranslated one."""
    return [[r["task"], r["mode"], r["camera"], f"{r['offsets']} x {r['states']}",
             f"{num(r['mae_mean'])} / {num(r['mae_max'])}",
             f"{num(100 * r['share_gt8_mean'])} / {num(100 * r['share_gt8_max'])}",
             "untranslated render" if r["mode"] == "robot + objects" else "contrast: objects left in place"]
            for r in d.get("rows", [])]


# kind: (title, what one row measures, columns before the baseline column, renderer)
KINDS: dict[str, tuple[str, str, str, Callable[[Doc], Rows]]] = {
    "env_throughput": ("Environment throughput", "One env-step = one 10 Hz policy step: 20 x 5 ms physics substeps "
                       "with the impedance controller, the observation, the cameras rendered; uniformly random "
                       "actions (contacts/world: active contacts per world at the end of the timed steps).",
                       "impl;setting;worlds;cameras;env-steps/s;step ms;render ms;compile s", env_throughput),
    "profile_env": ("Where an env step's time goes", "Each part jitted on its own, median of the timed calls.",
                    "part;worlds x res;ms per step;env-steps/s", profile_env),
    "physics_stability": ("Physics timestep and substeps", "Scripted expert; jitter = std of the TCP over the hold.",
                          "dt x substeps;expert success;max / mean |F| insert N;jitter hold um;"
                          "TCP RMS / max vs ref mm;NaN;env-steps/s", physics_stability),
    "wrist_visibility": ("Arm pixels in each camera", "TCP at each corner of the safety box.",
                         "camera;poses with arm pixels;max arm pixels;bodies seen", wrist_visibility),
    "homography_fidelity": ("Homography fidelity (fixed camera)", "Warped images against renders with the camera "
                            "moved; grey levels 0-255; table = pixels on the table plane.", "K;W m;MAE all;"
                            "PSNR all dB;MAE table;PSNR table dB;MAE off-table;border-replicated share",
                            homography_fidelity),
    "homography_fidelity_relocation": (
        "Homography fidelity and buffer turnover, object relocation", "The relocation's squashed front camera and "
        "the M training warps it with (exact on the trays' floor), at both reset states (ball in tray 0, in tray 1), "
        "every copy of each grid; warped against renders with the camera moved by -D; grey levels 0-255. Ball, trays: "
        "pixels where the truth or the warped image shows them (segmentation render); tray floor: the truth's pixels "
        "on the homography plane; table, arm: the truth's; replicated: source outside the image (share of all "
        "pixels; of ball and tray pixels).", "K;W m;copies x states;MAE all;MAE ball;MAE trays;MAE tray floor;"
        "MAE table;MAE arm;border-replicated share;share of ball+tray px replicated", homography_fidelity_relocation),
    "wrist_translation": ("Wrist images under a copy's translation", "The scene rendered with the robot and "
                          "the task's objects moved by grid offsets D_k (K = 27, W = 0.3 m) against the untranslated "
                          "render, at states of expert episodes; grey levels 0-255 (docs/SYMMETRY.md).",
                          "task;moved;camera;offsets x states;abs diff mean / max;% pixels > 8 levels mean / max",
                          wrist_translation),
    "buffer_throughput": ("Replay buffer sampling", "Two 128^2 cameras (wrist egocentric, front warped).",
                          "sampler;setting;transitions/s;ms per batch", buffer_throughput),
    "learner_throughput": ("Learner throughput", "RLPD critic updates/s, 10 critics, two cameras; U critic updates "
                           "per jitted call.", "res;dtype;batch;U;trunk;mode;lowering;critic updates/s",
                           learner_throughput),
    "profile_update": ("Where an update's time goes", "A trace of scanned update calls; GPU kernel time by name.",
                       "res;dtype;batch;U;agent overrides;critic updates/s (untraced);GPU ms per critic update;"
                       "top GPU kernels", profile_update),
    "train_breakdown": ("Where a training call's time goes", "The real Trainer call: whole (train), without updates "
                        "(collect), updates alone, one eval round.", "seeds;worlds x image;train ms/call;"
                        "collect ms/call;updates ms/call;ms per seed-update;eval round s", train_breakdown),
    "train_run": ("`train` runs (the README's main command)", "Eval success of the deterministic policy (8 "
                  "episodes per eval in the CPU profile); wall-clock from the run's start, compile included; robot "
                  "minutes = env steps / 10 Hz + 3.5 s per reset; nAUC standard form over the run's span.",
                  "task, profile;K;W m;seeds;env steps to 90% (reached);wall-clock s to 90%;robot min to 90%;"
                  "nAUC;final eval success;run wall-clock s", train_run),
    "prestudy": ("K x width pre-study (`python -m symmgrid_mjx study`)", "Eval success of the deterministic policy, "
                 "50 episodes per eval (robot regime: every 500 learner steps; throughput: every 1,024 env steps); "
                 "mean +- SEM over seeds; robot minutes = env steps / 10 Hz + "
                 "3.5 s per reset; nAUC standard = area / span per seed over env steps, paper form = the authors' "
                 "script; ratio interval: 95% bootstrap over seeds. K = 1 is every width's baseline.",
                 "task, regime;K;W m;runs;env steps to 90% (reached);robot min to 90%;"
                 "wall-clock s to 90% (compile incl.);nAUC;nAUC paper form;final success",
                 prestudy),
    "controller_rate": ("Controller rate: 5 ms x 20 against SERL's 1 kHz", "The same seeded resets and scripted "
                        "actions at both rates (`impl=c`, COMPLIANCE); differences of the 5 ms run from the 1 ms "
                        "run at each policy step.", "script;policy steps;TCP diff RMS / max mm;force diff RMS / max N;"
                        "expert success 5 / 1 ms;policy steps/s 5 / 1 ms", controller_rate),
    "reward_classifier": ("Reward classifier (`python -m symmgrid_mjx classifier`)", "Precision and recall of "
                          "sigmoid(logit) >= 0.5 against the privileged success on every state of fresh episodes "
                          "(scripted expert + per-world action noise; targets 0.99 / 0.95); near misses: negatives "
                          "within 3 cm of the goal.", "task;images;subset;episodes (states);precision;recall;"
                          "TP/FP/FN/TN;held-out precision / recall;collect / train / eval s", reward_classifier),
    "classifier_training": ("Training with the learned reward (`train --reward classifier`)", "Eval success is the "
                            "privileged success in both runs; false positives = training steps the classifier "
                            "rewarded that were not successes (summed over seeds on the mean row).",
                            "reward;K, W;seed;env steps to 90%;wall-clock to 90% s;nAUC;final eval success;"
                            "false positives", classifier_training),
    "robot_latency": ("Robot adapter latency", "Loopback round trips against `fake-robot`.",
                      "route;p50 ms;p95 ms;p99 ms;max ms", robot_latency),
}


# kind: further tables of the same JSONs in the kind's section, each (what one row measures, columns, renderer)
EXTRA_TABLES: dict[str, list[tuple[str, str, Callable[[Doc], Rows]]]] = {
    "homography_fidelity_relocation": [(
        "Buffer turnover in the `robot` regime (3.6M virtual entries = 3.6M / K^2 real per policy, FIFO, one world, "
        "the loop's 10,020 env steps), each policy its own buffer: the project's `buffer.replay` fed the owner stream "
        "of the scripted expert run reset-free (every episode a success: the directions alternate) or of a forward "
        "policy that never succeeds (every step forward's); age = env steps from insert to the end, over the held "
        "samplable transitions; real = `--capacity-unit real`.",
        "capacity unit;owner stream (policy: share of steps);K;real capacity;transitions received;evicted share;"
        "mean age at end (steps);oldest held (steps)", buffer_turnover)],
}


def kind_of(path: Path, d: Doc) -> str:
    return d.get("benchmark") or max((k for k in KINDS if path.name.startswith(k)), key=len, default=path.stem)


def cell(v: Any) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ")


def _table_rows(f: Path, d: Doc, fn: Callable[[Doc], Rows], rel: str) -> list[str]:
    """One JSON's rows of a table: device, date (and commit), the renderer's cells, the command on the first."""
    date = str(d.get("date", "-"))[:10] + (f", {d['git_commit']}" if d.get("git_commit") else "")
    lines = []
    for i, row in enumerate(fn(d)):
        cmd = f"`{d['command']}` (`{rel}/{f.name}`)" if i == 0 and d.get("command") else (
            f"`{rel}/{f.name}`" if i == 0 else "same run")
        lines.append("| " + " | ".join(cell(c) for c in [d.get("device", "-"), date, *row, cmd]) + " |")
    return lines


def render(results: Path, out: Path) -> str:
    files = sorted(results.glob("*.json"))
    by_kind: dict[str, list[tuple[Path, Doc]]] = {}
    for f in files:
        d = json.loads(f.read_text())
        by_kind.setdefault(kind_of(f, d), []).append((f, d))
    rel = Path(os.path.relpath(results, out.parent)).as_posix()
    lines = ["# Benchmark results", "",
             f"Generated by `python benchmarks/report.py` from `{rel}/*.json`; do not edit (history lives in git).",
             "Each row: one measured figure, its device, date (and code commit where recorded), the baseline "
             "measured in the same run, and the command that wrote the JSON (on the first row of each file).", ""]
    for kind in [*KINDS, *sorted(set(by_kind) - set(KINDS))]:
        if kind not in by_kind:
            continue
        title, intro, cols, fn = KINDS.get(kind, (kind, "", "figures", lambda d: [[", ".join(
            f"{k} {num(v)}" for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)), "-"]]))
        head = ["device", "date", *cols.split(";"), "baseline (same run)", "command"]
        lines += [f"## {title} (`{kind}`)", "", *([intro, ""] if intro else []),
                  "| " + " | ".join(map(cell, head)) + " |", "|" + "---|" * len(head)]
        figures = []
        for f, d in by_kind[kind]:
            lines += _table_rows(f, d, fn, rel)
            figures += [(f, name) for name in d.get("figures", [])]
        for intro_x, cols_x, fn_x in EXTRA_TABLES.get(kind, []):
            head = ["device", "date", *cols_x.split(";"), "baseline (same run)", "command"]
            lines += ["", intro_x, "", "| " + " | ".join(map(cell, head)) + " |", "|" + "---|" * len(head)]
            for f, d in by_kind[kind]:
                lines += _table_rows(f, d, fn_x, rel)
        for f, name in figures:
            if not (results / name).is_file():
                raise SystemExit(f"{f.name} names figure {name!r}, which is not in {results}")
            lines += ["", f"![{name}]({rel}/{name})"]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=HERE / "results", help="folder of the JSON files")
    ap.add_argument("--out", type=Path, default=HERE / "RESULTS.md", help="the Markdown file")
    ap.add_argument("--check", action="store_true", help="exit 1 if --out differs from what would be written")
    a = ap.parse_args(argv)
    n = sum(1 for p in a.results.iterdir() if p.is_file())
    if n > MAX_FILES:
        print(f"{a.results} holds {n} files; allowed: at most {MAX_FILES} (one current JSON per benchmark and device)")
        return 1
    text = render(a.results, a.out)
    if a.check:
        if not a.out.is_file() or a.out.read_text() != text:
            print(f"{a.out} is out of date with {a.results}/*.json; run: python benchmarks/report.py")
            return 1
        return 0
    a.out.write_text(text)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
