"""metadt-jax: Meta-DT in JAX. The functional API; the CLI (experiments/run.py) is a thin layer
over `run`."""
from metadt_jax.collect.build_datasets import (DatasetPolicies, collect_datasets,
                                               load_dataset_policies, rollout_datasets,
                                               save_dataset_policies, train_dataset_policies)
from metadt_jax.config import ALGOS, RunConfig, resolve
from metadt_jax.data.dataset import OfflineDataset, load_dataset, save_dataset
from metadt_jax.data.minari_io import export_minari, import_minari
from metadt_jax.errors import USER_ERRORS, MetaDTError
from metadt_jax.evaluate import PolicyParams, few_shot_score, make_evaluator
from metadt_jax.parallel import data_parallel
from metadt_jax.pipeline import (TrainedPolicy, load_trained, run, train_transformers,
                                 train_world_models)
from metadt_jax.prompt import select_complementary_prompt, select_prompt_start, window_error_sums
from metadt_jax.train.meta_dt import make_meta_dt_train, prepare_training_data
from metadt_jax.train.world_model import make_world_model_train

__all__ = [
    "ALGOS", "DatasetPolicies", "MetaDTError", "OfflineDataset", "PolicyParams", "RunConfig",
    "TrainedPolicy", "USER_ERRORS", "collect_datasets", "data_parallel", "export_minari",
    "few_shot_score", "import_minari", "load_dataset", "load_dataset_policies", "load_trained",
    "make_evaluator", "make_meta_dt_train", "make_world_model_train", "prepare_training_data",
    "resolve", "rollout_datasets", "run", "save_dataset", "save_dataset_policies",
    "select_complementary_prompt", "select_prompt_start", "train_dataset_policies",
    "train_transformers", "train_world_models", "window_error_sums",
]
