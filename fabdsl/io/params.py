"""Parameters as JSON objects: the `states`, `transition` and `initial` entries shared by
result files and the ``--params`` truth files of `fabdsl simulate`."""

from __future__ import annotations

import numpy as np

from ..errors import FabdslError


def params_to_json(compiled, states: np.ndarray, params: dict, occupancy=None) -> dict:
    """`states`, `transition` and `initial` of a result file."""
    values = compiled.values[states]
    present = [(compiled.family_key(f), f) for f in compiled.families]  # emissions' order
    rows = []
    for k, v in enumerate(values):
        row = {"value": float(v)}
        if occupancy is not None:
            row["occupancy"] = float(occupancy[k])
        for role in ("observation", "policy"):  # every state object has both keys (spec §7)
            row[role] = {}
        for i, (role, fam) in enumerate(present):
            row[role] = fam.state_to_json(params["emissions"][i], k)
            chosen = fam.complexity(params["emissions"][i], k)  # None: fixed complexity
            if chosen is not None:
                row.setdefault("complexity", {})[role] = chosen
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
        role = compiled.family_key(fam)
        entries = [row.get(role, {}) for row in rows]
        emissions.append(fam.state_from_json(entries, role, values, source))
    trans, init = compiled.transition_piece(), compiled.initial_piece()
    transition = trans.from_json(obj["transition"], K)
    if init.learned and "initial" not in obj:
        raise FabdslError(f"{source}: the model learns its initial distribution; give "
                          f"'initial': {{'probs': [...]}} with {K} entries")
    initial = init.from_json(obj.get("initial"), K, states)
    if getattr(init, "couple", None) is not None:  # fd.Stationary: p0 from the transition
        initial = init.couple.initial(transition)
    return states, {"emissions": emissions, "transition": transition, "initial": initial}
