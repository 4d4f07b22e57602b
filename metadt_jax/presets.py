"""How a preset's stage keys apply to one run, shared by the Meta-DT and TD-baseline presets.

A preset maps stage -> field values. A key "stage@qualifier" holds values for the runs whose
dataset type or algorithm is that qualifier only (paper Table 6 trains Meta-DT longer on the
Expert and Mixed data; CORRO and CSRO's originals use other critic steps and discounts)."""
from typing import Any, Dict, Iterable


def preset_stage_fields(preset: Dict[str, Dict[str, Any]],
                        qualifiers: Iterable[str]) -> Dict[str, Dict[str, Any]]:
    """stage -> fields of one run: the plain "stage" key's values, updated by those of every
    "stage@q" key whose q is one of the run's `qualifiers` (e.g. its dataset and algorithm)."""
    qualifiers = set(qualifiers)
    fields: Dict[str, Dict[str, Any]] = {k: dict(v) for k, v in preset.items() if "@" not in k}
    for key, values in preset.items():
        stage, _, only_for = key.partition("@")
        if only_for in qualifiers:
            fields.setdefault(stage, {}).update(values)
    return fields


def preset_qualifiers(preset: Dict[str, Dict[str, Any]]) -> set:
    """The qualifiers a preset's keys name ({"expert", "corro", ...}), for checking them."""
    return {key.partition("@")[2] for key in preset if "@" in key}
