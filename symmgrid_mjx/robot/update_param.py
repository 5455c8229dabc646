"""SERL's `/update_param` names <-> `controller.ImpedanceParams`, and their validation: the one table of names.

serl_franka_controllers' dynamic_reconfigure parameters (cfg/compliance_param.cfg of
rail-berkeley/serl_franka_controllers 1f140ef, cited as `cfg:LINE`) map onto `ImpedanceParams` fields here
only, for the simulated env (`envs.base.controller_params`: a task's COMPLIANCE_PARAM / PRECISION_PARAM),
the robot client (`hardware.client`) and the fake robot server. The stdlib only: it works on the
dataclass's fields, so the client loads no JAX. Also the overflow-safe JSON number check (`json_float`)
and one-line value rendering (`show_value`) that the validation, the client and the fake server share.

Every value must be a finite number inside its cfg range (`SERL_PARAM_RANGES`); the real dynamic_reconfigure
server clamps an out-of-range value silently, ours refuses it (ValueError, one line naming the parameter,
its value and what is allowed), so a mistake is seen, not hidden. `translational_ki` / `rotational_ki`
are accepted for SERL's `translational_Ki` / `rotational_Ki`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # annotations only: robot.controller imports JAX
    from symmgrid_mjx.robot import controller as ctl

AXES = ("x", "y", "z")
_CLIP_RANGE = (0.0, 0.1)  # every translational_clip_* (m) and rotational_clip_* (rad): cfg:14-25

# SERL name -> (ImpedanceParams field, axis index into the field's (x, y, z) tuple or None, (min, max) of its
# `gen.add`). Scalars first, then the 12 per-axis clips: SERL's `{kind}_clip_{a}` bounds the error from
# above (`{kind}_clip`), `{kind}_clip_neg_{a}` from below by minus it (`{kind}_clip_neg`)
# (src/cartesian_impedance_controller.cpp:263-266).
_TABLE: Mapping[str, tuple[str, int | None, tuple[float, float]]] = {
    "translational_stiffness": ("translational_stiffness", None, (0.0, 6000.0)),  # cfg:8
    "rotational_stiffness": ("rotational_stiffness", None, (0.0, 300.0)),  # cfg:10
    "translational_damping": ("translational_damping", None, (0.0, 400.0)),  # cfg:9
    "rotational_damping": ("rotational_damping", None, (0.0, 30.0)),  # cfg:11
    "translational_Ki": ("translational_ki", None, (0.0, 100.0)),  # cfg:26
    "rotational_Ki": ("rotational_ki", None, (0.0, 100.0)),  # cfg:27
    "nullspace_stiffness": ("nullspace_stiffness", None, (0.0, 100.0)),  # cfg:12
    "joint1_nullspace_stiffness": ("joint1_nullspace_stiffness", None, (0.0, 100.0)),  # cfg:13
} | {
    f"{kind}_clip_{neg}{a}": (f"{kind}_clip{'_neg' if neg else ''}", i, _CLIP_RANGE)
    for kind in ("translational", "rotational") for neg in ("", "neg_") for i, a in enumerate(AXES)
}
_ALIASES = {"translational_ki": "translational_Ki", "rotational_ki": "rotational_Ki"}
_CLIP_FIELDS = tuple(dict.fromkeys(field for field, i, _ in _TABLE.values() if i is not None))

# Allowed range of every `/update_param` value: (min, max) of each `gen.add(...)` in cfg/compliance_param.cfg.
SERL_PARAM_RANGES: Mapping[str, tuple[float, float]] = {name: rng for name, (_, _, rng) in _TABLE.items()}

_ALLOWED_NAMES = (", ".join(name for name, (_, i, _) in _TABLE.items() if i is None)
                  + ", {translational,rotational}_clip_{x,y,z,neg_x,neg_y,neg_z}")


def json_float(v: Any) -> float | None:
    """`v` as a float if it is a JSON number (not a bool) that is finite as a float, else None.

    Overflow-safe: a huge JSON integer (10**400) is None, not an OverflowError."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def show_value(v: Any) -> str:
    """A short one-line rendering of a JSON value for error messages (huge integers abbreviated)."""
    if isinstance(v, int) and not isinstance(v, bool) and v.bit_length() > 64:
        return f"{'-' if v < 0 else ''}<integer of ~{int(v.bit_length() * 0.30103) + 1} digits>"
    text = json.dumps(v) if isinstance(v, str | list | dict) else repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def serl_param_names() -> tuple[str, ...]:
    """Every SERL `/update_param` name, scalars first, then the 12 per-axis clips."""
    return tuple(_TABLE)


def impedance_to_serl(p: ctl.ImpedanceParams) -> dict[str, float]:
    """The `/update_param` body that sets every SERL parameter to `p`'s values."""
    return {name: float(getattr(p, field) if i is None else getattr(p, field)[i])
            for name, (field, i, _) in _TABLE.items()}


def check_serl_params(update: Mapping[str, Any]) -> None:
    """ValueError (one line naming the parameter, its value and what is allowed) on an unknown SERL
    parameter name, a value that is not a finite number, or one outside `SERL_PARAM_RANGES`."""
    for raw, v in update.items():
        key = _ALIASES.get(raw, raw)
        if key not in SERL_PARAM_RANGES:
            raise ValueError(f"unknown parameter {show_value(raw)}; allowed: {_ALLOWED_NAMES}")
        lo, hi = SERL_PARAM_RANGES[key]
        f = json_float(v)
        if f is None:
            raise ValueError(f"parameter {raw!r}={show_value(v)} is not a finite number; allowed: {lo:g}..{hi:g}")
        if not lo <= f <= hi:
            raise ValueError(f"parameter {raw!r}={f:g} out of range; allowed: {lo:g}..{hi:g} "
                             "(serl_franka_controllers compliance_param.cfg)")


def impedance_from_serl(update: Mapping[str, Any], base: ctl.ImpedanceParams) -> ctl.ImpedanceParams:
    """`base` with the SERL parameters in `update` applied (a partial update, as dynamic_reconfigure
    does). ValueError as `check_serl_params`."""
    check_serl_params(update)
    fields: dict[str, Any] = {f: list(getattr(base, f)) for f in _CLIP_FIELDS}
    for raw, v in update.items():
        field, i, _ = _TABLE[_ALIASES.get(raw, raw)]
        if i is None:
            fields[field] = float(v)
        else:
            fields[field][i] = float(v)
    return dataclasses.replace(base, **{f: tuple(v) if f in _CLIP_FIELDS else v for f, v in fields.items()})
