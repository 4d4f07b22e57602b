"""The TD-based baselines of the paper's comparison (Sec. 5.1): CORRO (corro.py) and CSRO
(csro.py) on a shared z-conditioned TD3+BC (td_agent.py), their stages (stages.py) and configs
(config.py). Selected with `--algo corro|csro`; the results have the Meta-DT family's format.
A new TD baseline is a module with its encoder stage's config and stage builder, and one
`register_td_baseline` line."""
from metadt_jax.algos.td.config import CORROConfig, CSROConfig, validate_corro, validate_csro
from metadt_jax.algos.td.stages import corro_stages, csro_stages, register_td_baseline

register_td_baseline("corro", CORROConfig, corro_stages, validate=validate_corro)
register_td_baseline("csro", CSROConfig, csro_stages, validate=validate_csro)
