"""metadt-jax: Meta-DT in JAX. The functional API; the CLI (experiments/run.py) is a thin layer
over `run`. Importing the package registers every algorithm family (`metadt_jax.algos`).

Layers, each importing only from those below it (tests/test_layers.py): experiments ->
pipeline -> algos/<family> -> algos/common -> collect, models, data -> cache, configs -> core
-> envs."""
from metadt_jax.algos.common import few_shot_score
from metadt_jax.algos.meta_dt.evaluate import PolicyParams, make_evaluator
from metadt_jax.algos.meta_dt.prompt import (select_complementary_prompt, select_prompt_start,
                                             window_error_sums)
from metadt_jax.algos.meta_dt.stages import (TrainedPolicy, load_trained, train_transformers,
                                             train_world_models)
from metadt_jax.algos.meta_dt.train_transformer import make_meta_dt_train, prepare_training_data
from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train
from metadt_jax.collect.build_datasets import (DatasetPolicies, SACRecord, collect_datasets,
                                               load_dataset_policies, rollout_datasets,
                                               save_dataset_policies, select_dataset_policies,
                                               train_dataset_policies, train_sac_record)
from metadt_jax.configs import ALGORITHMS, RunConfig, resolve
from metadt_jax.core.errors import USER_ERRORS, MetaDTError
from metadt_jax.core.parallel import data_parallel
from metadt_jax.data.dataset import OfflineDataset, load_dataset, save_dataset
from metadt_jax.data.minari_io import export_minari, import_minari
from metadt_jax.pipeline import run

__all__ = [
    "ALGORITHMS", "DatasetPolicies", "MetaDTError", "OfflineDataset", "PolicyParams",
    "RunConfig", "SACRecord", "TrainedPolicy", "USER_ERRORS", "collect_datasets",
    "data_parallel", "export_minari", "few_shot_score", "import_minari", "load_dataset",
    "load_dataset_policies", "load_trained", "make_evaluator", "make_meta_dt_train",
    "make_world_model_train", "prepare_training_data", "resolve", "rollout_datasets", "run",
    "save_dataset", "save_dataset_policies", "select_complementary_prompt",
    "select_dataset_policies", "select_prompt_start", "train_dataset_policies",
    "train_sac_record", "train_transformers", "train_world_models", "window_error_sums",
]
