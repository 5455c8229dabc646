"""The CLI's RunLogger from synthetic progress events (no training): metrics rows kept, one eval line per eval,
and the goal angle only for a task whose success has an orientation condition (`Task.GOAL_ANGLE`)."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from symmgrid_mjx.envs.registry import get_task
from symmgrid_mjx.training import logs


def _eval_row(steps: int) -> dict:
    return {"seed": 0, "env_steps": steps, "updates": steps, "episodes": steps // 100, "wall_s": 1.0 + steps,
            "eval_success": 0.5, "eval_goal_distance": 0.03, "eval_goal_angle": 0.1, "eval_episodes": 8}


@pytest.mark.parametrize("task", ["peg_insert", "cable_route", "object_relocation"])
def test_eval_line_and_plot_show_the_angle_only_where_the_success_has_one(tmp_path, task) -> None:
    angle = get_task(task).task_cls.GOAL_ANGLE
    assert angle == (task == "peg_insert")  # cable: the rope seated; relocation: the ball in the tray
    lines = []
    logger = logs.RunLogger(tmp_path, 200, progress=False, log=lines.append, tensorboard=False, goal_angle=angle)
    logger(logs.Progress("train", 100, [{"seed": 0, "env_steps": 100, "updates": 100, "wall_s": 5.0,
                                         "episodes": 1, "train_success": 0.0}]))
    for steps in (0, 200):
        logger(logs.Progress("eval", steps, [_eval_row(steps)]))
    logger.close()
    assert len(lines) == 2 and all("final goal distance [3.0] cm" in x for x in lines)
    assert all(("angle [5.7] deg" in x) == angle for x in lines)
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [100, 0, 200] and rows[1]["eval_goal_angle"] == 0.1  # still recorded
    w, h = Image.open(tmp_path / "learning_curve.png").size
    assert w / h == pytest.approx((18 if angle else 13.5) / 3.6, rel=0.02)  # four panels, or three
