"""Parameters as JSON objects: the `states`, `transition` and `initial` entries shared by
result files and the ``--params`` truth files of `fabdsl simulate`."""

from __future__ import annotations

import numpy as np

from ..errors import FabdslError

ROLES = ("observation", "policy")


def _family_for(bound_or_compiled, role):
    compiled = getattr(bound_or_compiled, "compiled", bound_or_compiled)
    return compiled.observation if role == "observation" else compiled.policy


def family_params_to_json(fam, params: dict, k: int) -> dict:
    """One state's free parameters: a float, or a list for vector data or parameters."""
    out = {}
    for p in fam.free:
        row = np.asarray(params[p.name])[k]
        scalar = p.size is None and fam.variable.space.dim is None
        out[p.name] = float(row[0]) if scalar else [float(v) for v in np.ravel(row)]
    return out


def params_to_json(compiled, states: np.ndarray, params: dict, occupancy=None) -> dict:
    """`states`, `transition` and `initial` of a result file."""
    values = compiled.values[states]
    fams = [("observation", compiled.observation), ("policy", compiled.policy)]
    rows = []
    for k, v in enumerate(values):
        row = {"value": float(v)}
        if occupancy is not None:
            row["occupancy"] = float(occupancy[k])
        present = [f for f in fams if f[1] is not None]
        for role, _ in fams:  # every state object has both keys (spec §7)
            row[role] = {}
        for i, (role, fam) in enumerate(present):
            row[role] = family_params_to_json(fam, params["emissions"][i], k)
        rows.append(row)
    trans, init = compiled.transition_piece(), compiled.initial_piece()
    return {"states": rows, "transition": trans.to_json(params["transition"]),
            "initial": init.to_json(params["initial"])}


def params_from_json(compiled, obj: dict, source: str) -> tuple[np.ndarray, dict]:
    """(state indices, parameters) from a truth or result file; errors name `source`."""
    try:
        return _params_from_json(compiled, obj, source)
    except FabdslError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise FabdslError(
            f"{source}: cannot read the parameters ({type(exc).__name__}: {exc}); expected "
            f"'states' (objects with 'value' and free parameters per family) and "
            f"'transition' with 'probs'"
        ) from None


def _params_from_json(compiled, obj, source):
    rows = obj["states"]
    if not isinstance(rows, list) or not rows:
        raise FabdslError(f"{source}: 'states' must be a non-empty list")
    values = [float(r["value"]) for r in rows]
    states = []
    for v in values:
        match = np.flatnonzero(np.isclose(compiled.values, v))
        if match.size == 0:
            raise FabdslError(
                f"{source}: state value {v:g} is not one of the model's state values "
                f"{', '.join(f'{x:g}' for x in compiled.values)}"
            )
        states.append(int(match[0]))
    states = np.array(states)
    K = len(states)
    emissions = []
    for fam in compiled.families:
        role = fam.role if fam.role == "observation" else "policy"
        params = {}
        for p in fam.free:
            cols = []
            for r, row in enumerate(rows):
                entry = row.get(role, {})
                if p.name not in entry:
                    raise FabdslError(
                        f"{source}: state {r} (value {values[r]:g}) has no {role} parameter "
                        f"{p.name!r}"
                    )
                cols.append(np.atleast_1d(np.asarray(entry[p.name], dtype=float)))
            arr = np.array(cols)
            want = fam.width if p.size is None else p.size
            if arr.shape != (K, want):
                raise FabdslError(
                    f"{source}: {role} parameter {p.name!r} needs {want} entries per state"
                )
            if not np.all(p.constraint.feasible(arr if p.size else arr)):
                raise FabdslError(
                    f"{source}: {role} parameter {p.name!r} violates its constraint "
                    f"{p.constraint.name}"
                )
            params[p.name] = arr
        emissions.append(params)
    trans, init = compiled.transition_piece(), compiled.initial_piece()
    transition = trans.from_json(obj["transition"], K)
    if init.learned and "initial" not in obj:
        raise FabdslError(f"{source}: the model learns its initial distribution; give "
                          f"'initial': {{'probs': [...]}} with {K} entries")
    initial = init.from_json(obj.get("initial"), K, states)
    return states, {"emissions": emissions, "transition": transition, "initial": initial}
