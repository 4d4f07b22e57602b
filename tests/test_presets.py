from envs import ENVS
from metadt_jax.configs import ALGORITHMS, DATASETS, algo_names, env_presets, resolve
from metadt_jax.configs.presets import preset_qualifiers, preset_stage_fields


def test_qualified_keys_apply_after_the_plain_key_for_matching_runs_only():
    preset = {"meta_dt": {"steps": 100, "lr": 1.0}, "meta_dt@expert": {"steps": 300},
              "td@corro": {"gamma": 0.99}, "td@csro": {"gamma": 0.9}}
    assert preset_stage_fields(preset, ("medium", "meta_dt")) == \
        {"meta_dt": {"steps": 100, "lr": 1.0}}
    assert preset_stage_fields(preset, ("expert", "corro")) == \
        {"meta_dt": {"steps": 300, "lr": 1.0}, "td": {"gamma": 0.99}}
    fields = preset_stage_fields(preset, ("expert",))
    fields["meta_dt"]["steps"] = 1                 # the result is a copy: the preset is intact
    assert preset["meta_dt"] == {"steps": 100, "lr": 1.0}
    assert preset_qualifiers(preset) == {"expert", "corro", "csro"}


def test_every_preset_qualifier_names_a_dataset_or_an_algorithm():
    # A misspelt qualifier ("meta_dt@exprt") would apply to no run, silently.
    known = set(DATASETS) | set(algo_names())
    for env in ENVS.names():
        for presets in [env_presets(env)] + [ALGORITHMS.get(a).presets(env)
                                             for a in algo_names()]:
            for name, preset in presets.items():
                assert preset_qualifiers(preset) <= known, (env, name, preset_qualifiers(preset))


def test_the_baselines_take_their_per_algorithm_paper_values():
    corro = resolve("point_robot", "paper", algo="corro")
    csro = resolve("point_robot", "paper", algo="csro")
    assert (corro.td.steps, corro.td.gamma) == (200000, 0.99)
    assert (csro.td.steps, csro.td.gamma) == (65000, 0.9)
    assert corro.td.batch_size == csro.td.batch_size == 4096
