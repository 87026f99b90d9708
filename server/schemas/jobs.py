"""Training job schemas."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, field_validator

from reactive_dmp.artifacts import MAX_NAME_CHARS
from reactive_dmp.demos.training_set import TRAINABLE_SHAPES

from .common import Page


class JobCreate(BaseModel):
    """Start a training job on the stored demonstrations."""

    # extra fields refused: a misspelt option ("max_epoch") would otherwise train with the default
    model_config = {"extra": "forbid", "json_schema_extra": {"examples": [
        {"shapes": ["sphere"], "algorithm": "nn", "seed": 0, "activate": "if_better", "max_epochs": 50}]}}

    # an empty list selects nothing, and read as "all" it would train on what was not asked for: refused
    shapes: list[str] | None = Field(default=None, min_length=1,
                                     description="obstacle shapes to train on (default all); only "
                                                 "demonstrations with one obstacle each are used (the coupling "
                                                 "term is learned per obstacle), the model card counts the others "
                                                 "as training.skipped_multi_obstacle_demos")
    settings: list[str] | None = Field(default=None, min_length=1, description="settings to train on (default all)")
    baseline_settings: list[str] | None = Field(
        default=None, min_length=1,
        description="settings of the obstacle-free demonstrations the baseline primitive is fitted on (default all; "
                    "select one task's where the store holds several)")
    algorithm: Literal["nn", "nn-adam", "rai2014"] = "nn"
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    activate: Literal["never", "always", "if_better"] = "never"
    name: str | None = Field(default=None, max_length=MAX_NAME_CHARS)
    max_epochs: int | None = Field(default=None, ge=1, le=10000)
    restarts: int | None = Field(default=None, ge=1, le=20)
    select: Literal["first", "closed_loop"] | None = Field(
        default=None, description="network selection of train_from_demonstrations (default: the library's)")
    candidates: int | None = Field(default=None, ge=1, le=20, description="closed-loop selection: max trainings")
    augment: int | None = Field(default=None, ge=0, le=20, description="input-noise copies of the training rows")
    closed_loop_rounds: int | None = Field(
        default=None, ge=0, le=10,
        description="closed-loop data aggregation (DAgger) rounds at most; 0 = the paper's training "
                    "(default: the library's, 3)")
    fade_aware: bool | None = Field(
        default=None, description="fit the network so that its output after the post-processing's fade equals "
                                  "the demonstrated coupling (default: the library's, on); false = the paper's targets")
    unroll_tuning: bool | None = Field(
        default=None, description="tune a net that still fails the closed-loop check by gradient steps through its "
                                  "own unroll on the training settings (default: the library's, on); false = off")
    preprocess: bool = Field(
        default=False, description="apply the reference preprocessing (trim the still ends, resample to 300 Hz, "
                                   "zero-phase low-pass) to the stored demonstrations before training: for raw "
                                   "captures, as `reactive-dmp train --preprocess`")
    primitive: Literal["auto", "fit", "active"] = Field(
        default="auto", description="fit the baseline from stored baseline demos, take the active model's, "
                                    "or auto (fit when baseline demos exist)")


    @field_validator("shapes")
    @classmethod
    def _known_shapes(cls, shapes: list[str] | None) -> list[str] | None:
        # named here: otherwise "no stored demonstrations match shapes=['banana']" reads as missing data
        known = TRAINABLE_SHAPES
        if "mixed" in (shapes or []):
            raise ValueError("'mixed' demonstrations (several obstacles each) are never trained on: the coupling "
                             f"term is learned per obstacle; the shapes are {', '.join(known)}")
        unknown = [s for s in shapes or [] if s not in known]
        if unknown:
            what = "is not an obstacle shape" if len(unknown) == 1 else "are no obstacle shapes"
            raise ValueError(f"{unknown} {what}; the shapes are {', '.join(known)}")
        return shapes


class LossPoint(BaseModel):
    restart: int | None = None
    epoch: int | None = None
    train_mse: float | None = None
    val_mse: float | None = None


class JobPublic(BaseModel):
    id: int
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    params: dict[str, Any]
    progress: float
    info: dict[str, Any]
    model_id: int | None
    activated: bool
    error: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None


class JobDetail(JobPublic):
    loss_curve: list[LossPoint]


class JobList(Page):
    items: list[JobPublic]
