"""Demonstrations: containers, file formats, validation, the reference preprocessing and a synthetic
human-like demonstrator.

Everything here is in SI units (s, m, m/s, m/s^2) and the world frame.

* :class:`Demonstration`, :class:`Dataset` (``types``)
* :func:`load_demonstration`, :func:`save_demonstration`, :func:`load_dataset`, :func:`save_dataset`,
  :func:`read_reference_folder`, :func:`write_reference_folder`, :func:`read_dataset_folder` (either
  layout, :func:`dataset_layout`) (``io``)
* :func:`select_training_demos`: the baseline and single-obstacle demos a training run uses (``training_set``)
* :func:`validate_demonstration`, :func:`check_against_baseline`, :class:`DemonstrationError` (``validate``)
* :func:`preprocess`, :func:`preprocess_arrays` (``preprocess``)
* :func:`generate_dataset`, :func:`generate_setting`, :func:`generate_baseline`,
  :func:`demos_generate_main` (``synthetic``)
"""

from .io import (
    dataset_layout,
    load_dataset,
    load_demonstration,
    read_dataset_folder,
    read_reference_file,
    read_reference_folder,
    save_dataset,
    save_demonstration,
    write_reference_folder,
)
from .preprocess import preprocess, preprocess_arrays
from .synthetic import (
    AUTHORS_GOAL,
    AUTHORS_START,
    AUTHORS_TAU,
    DemonstratorConfig,
    demos_generate_main,
    generate_baseline,
    generate_dataset,
    generate_setting,
)
from .training_set import TrainingDemos, select_training_demos
from .types import Dataset, Demonstration, DemonstrationError
from .validate import check_against_baseline, validate_demonstration

__all__ = [
    "AUTHORS_GOAL",
    "AUTHORS_START",
    "AUTHORS_TAU",
    "Dataset",
    "Demonstration",
    "DemonstrationError",
    "DemonstratorConfig",
    "TrainingDemos",
    "check_against_baseline",
    "dataset_layout",
    "demos_generate_main",
    "generate_baseline",
    "generate_dataset",
    "generate_setting",
    "load_dataset",
    "load_demonstration",
    "preprocess",
    "preprocess_arrays",
    "read_dataset_folder",
    "read_reference_file",
    "read_reference_folder",
    "save_dataset",
    "save_demonstration",
    "select_training_demos",
    "validate_demonstration",
    "write_reference_folder",
]
