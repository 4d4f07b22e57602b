"""The Meta-DT family: Meta-DT and every algorithm that is a config of its backbone (DT,
Prompt-DT, Generalized DT and the ablations), sharing its stages (`stages.py`): the world model
(Alg. 1, `train_world_model.py`), the transformer (Alg. 2, `train_transformer.py`) with the
complementary prompt (Alg. 3, `prompt.py`), and the evaluation (Alg. 4, 5, `evaluate.py`). The
model's input window is built by `inputs.py` for training and evaluation alike. A new variant is
one `register_variant` line."""
import dataclasses

from metadt_jax.algos.common import FAMILIES, Family
from metadt_jax.algos.meta_dt.stages import FAMILY, peak_bytes, train_and_evaluate
from metadt_jax.configs import ALGORITHMS, Algorithm, MetaDTConfig
from metadt_jax.core.checks import check_eval_every


def validate(cfg) -> None:
    """What bounds eval.eval_every in this family: the transformer's log interval and steps."""
    check_eval_every(cfg.eval.eval_every, "meta_dt", cfg.meta_dt.log_every, cfg.meta_dt.steps)


def register_variant(name: str, transform) -> None:
    """An algorithm of this family: `transform` maps the Meta-DT config to the variant's."""
    ALGORITHMS.register(name, Algorithm(FAMILY, transform=transform, validate=validate))


_DEFAULTS = MetaDTConfig()


def without_prompt(c, **changes):
    """The config with no prompt, its prompt-window fields back at their defaults: they do
    nothing without a prompt, so a preset's prompt rule leaves these models' hashes alone."""
    return dataclasses.replace(c, use_prompt=False, prompt_selection=_DEFAULTS.prompt_selection,
                               prompt_min_start=_DEFAULTS.prompt_min_start, **changes)


FAMILIES.register(FAMILY, Family(train_and_evaluate, peak_bytes))
register_variant("meta_dt", lambda c: c)
register_variant("dt", lambda c: without_prompt(c, use_context=False))
# Prompt-DT's prompts are uniform segments of expert demos from any step (min_start 0), also
# where a preset gives Meta-DT the original's rule.
register_variant("prompt_dt", lambda c: dataclasses.replace(
    c, use_context=False, use_prompt=True, prompt_selection="random", prompt_min_start=0,
    prompt_source="expert_demos"))
register_variant("generalized_dt", lambda c: without_prompt(
    c, use_context=False, return_token="histogram"))
register_variant("wo_context", lambda c: dataclasses.replace(c, use_context=False))
register_variant("wo_com", lambda c: dataclasses.replace(c, prompt_selection="random"))
register_variant("wo_prompt", without_prompt)
