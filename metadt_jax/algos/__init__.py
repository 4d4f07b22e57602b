"""The algorithm families, each a package that owns its stages, configs and presets and
registers its algorithms (`configs.ALGORITHMS`) and itself (`algos.common.FAMILIES`) when
imported: the Meta-DT family (`meta_dt`: Meta-DT, DT, Prompt-DT, Generalized DT, ablations) and
the TD baselines (`td`: CORRO, CSRO). A new family is one package imported here."""
from metadt_jax.algos import meta_dt, td

__all__ = ["meta_dt", "td"]
