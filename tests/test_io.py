"""metadt_jax.core.io: the JSON layout of every written report, and atomic writes."""
import json
import os

import pytest

from metadt_jax.core.io import json_text, write_json


def test_arrays_of_scalars_take_one_line_and_objects_one_key_a_line():
    obj = {"b": [[1.5, 2], [3, None]], "a": {"y": True, "x": "s"}, "c": [{"k": 1}], "d": []}
    assert json_text(obj) == (
        '{\n'
        '  "a": {\n'
        '    "x": "s",\n'
        '    "y": true\n'
        '  },\n'
        '  "b": [[1.5, 2], [3, null]],\n'
        '  "c": [\n'
        '    {\n'
        '      "k": 1\n'
        '    }\n'
        '  ],\n'
        '  "d": []\n'
        '}')


@pytest.mark.parametrize("obj", [
    {"traces": {"agent": [[[0.1, -2.5e-07], [3.0, 4.0]]]}, "seeds": [0, 1], "n": 3},
    {2: "int keys", 1: [1, 2]}, {"nested": [[{"a": []}], [1.0]]},
    [], {}, "text", 1.25, None, [[], [[]]],
])
def test_json_text_parses_to_what_json_dumps_writes(obj):
    assert json.loads(json_text(obj)) == json.loads(json.dumps(obj, sort_keys=True))


def test_write_json_refuses_nan_and_leaves_no_file(tmp_path):
    path = tmp_path / "x.json"
    with pytest.raises(ValueError):
        write_json(str(path), {"curve": [1.0, float("inf")]})
    assert os.listdir(tmp_path) == []


def test_write_json_ends_in_a_newline_and_reads_back(tmp_path):
    path = tmp_path / "sub" / "r.json"
    write_json(str(path), {"test_return_per_seed": [-97.9, -95.3]})
    text = path.read_text()
    assert text.endswith("}\n") and json.loads(text) == {"test_return_per_seed": [-97.9, -95.3]}
