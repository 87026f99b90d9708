"""The shipped model's recipe still describes the data the shipped model was trained on."""

import json
from pathlib import Path

import numpy as np

from reactive_dmp.default_model import DEFAULT_RECIPE
from reactive_dmp.demos.synthetic import DemonstratorConfig, generate_setting

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "default.json"


def _demonstrated_steps(config: DemonstratorConfig) -> int:
    """Feature rows of the recipe's avoidance demonstrations before thinning: one per sample but the
    last (which has no one-step-shifted target)."""
    return sum(len(d.t) - 1 for shape in DEFAULT_RECIPE["shapes"] for i in range(DEFAULT_RECIPE["n_settings"])
                for d in generate_setting(shape, i, seed=DEFAULT_RECIPE["seed"], n_demos=DEFAULT_RECIPE["n_demos"],
                                          config=config))


def test_the_recipe_regenerates_the_shipped_models_demonstrations() -> None:
    # the demonstrator's defaults moved on (synthetic/5); the recipe pins the preference the shipped
    # model's demonstrations were made with, and their sample count is the one on its card
    card = json.loads(SHIPPED.read_text())["training"]["data"]
    config = DemonstratorConfig.from_options(DEFAULT_RECIPE["demonstrator"])
    assert config != DemonstratorConfig()
    steps = _demonstrated_steps(config)
    # (synthetic/5's defaults give 24,798 rows against the card's 24,645)
    assert np.arange(0, steps, card["row_stride"]).size == card["n_samples"], (steps, card)
