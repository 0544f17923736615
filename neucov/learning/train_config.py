"""The learning room's settings: the covariance network (``model``) and its training (``train``).

Import-cheap (pydantic only): neucov.config composes these sections; the derived objects the
training loop uses (augmentation, sampling law) are properties of TrainConfig.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field

from neucov.sections import _Section

if TYPE_CHECKING:
    from neucov.learning.data import AugmentSpec, SamplingSpec


class ModelConfig(_Section):
    """Covariance network: backbone, size and the scan reduction it is fed.

    ``size`` picks the widths (`neucov.learning.model` holds the tables): "paper" is the
    official Cylinder3D (w = 32, 480 x 360 x 32 grid) or PointNet++ SSG with 3 levels, "small"
    trains in minutes on a CPU, "tiny" is for tests. ``covariance_from`` is Cylinder3D's level
    the head pools ("bottleneck" skips the decoder, about 2.5x faster). ``n_points`` is the
    fixed point count of a PointNet++ input (scans are sub-sampled or padded to it).
    ``closed_form_input`` "hessian" makes the hybrid variant: the head also takes the
    point-to-plane Hessian's covariance at the ICP result and predicts a learned correction of
    it (`neucov.models.head.ClosedFormCorrectionHead`); "regrid" the same with the shifted
    voxel grids' covariance at the ICP result (`neucov.generation.regrid`, the covariance
    column ``cov_regrid_icp``: needs local_map.grid_shifts); "none" is the paper's scan-only
    model.
    ``hybrid_base``: what the hybrid's correction starts from, fitted on the training split
    before the first epoch: "closed_form", the closed form times the scale of least mean KL
    (`fit_closed_form_scale`), or "mean_blend", the log-Euclidean blend of that with the
    training mean covariance, its weight of least mean KL (`fit_mean_blend`), or "mean_sum",
    c C + w mean with c and w of least mean KL (`fit_mean_sum`: the form for the shifted grids'
    covariance, which holds one part of the error and leaves the rest to the mean).
    ``map_features``: every scan point also carries its features against the prior map (draw
    0, the filter's) at the ICP result (`neucov.learning.map_features`: nearest-map distance,
    point-to-plane residual, map normal, inlier flag), so the network sees what the error
    depends on; training reads each scan's ICP result from the trials table (trial 0).
    """

    backbone: Literal["cylinder3d", "pointnet2"] = "cylinder3d"
    size: Literal["tiny", "small", "paper"] = "paper"
    covariance_from: Literal["decoder", "bottleneck"] = "decoder"
    scan_voxel_m: float = Field(0.1, ge=0)
    n_points: int = Field(16384, ge=16)
    closed_form_input: Literal["none", "hessian", "regrid"] = "none"
    hybrid_base: Literal["closed_form", "mean_blend", "mean_sum"] = "mean_blend"
    map_features: bool = False


class TrainConfig(_Section):
    """Training of the covariance model and of the segmentation pre-training.

    Loss: alpha * KL + beta * Huber_delta (paper: alpha 0.1, beta 0.9). ``samples_per_epoch``
    draws with replacement; 0 means the size of the training split. ``sampling``: "paper" draws
    with probability proportional to max |Y_ij|, "tempered" proportional to max |Y_ij|^gamma
    (``sampling_gamma``) mixed with the uniform law (``sampling_uniform_mix``), "uniform" gives
    every scan the same weight; the effective sample size of the weights is logged.
    ``patience`` epochs without a better validation score stop the run, and the best epoch's
    weights are kept; ``early_stopping`` names the score: "mean_kl" (the paper's validation KL)
    or "median_kl" (the median over the validation scans, which a few wide targets cannot set).
    ``kl_direction`` is the KL of the loss and of that score: "prediction_to_target",
    KL(N(0, Y_hat) || N(0, Y)), the paper's; "target_to_prediction", KL(N(0, Y) || N(0, Y_hat)),
    the proper score when each target is one draw of a random matrix, as in the deployment
    regime (`neucov.learning.loss.directed_kl` says why).
    ``init_from`` is an MLflow model URI or a checkpoint path whose backbone weights start the
    run. ``compare_closed_form_inputs``: models the pipeline also trains, beside the configured
    one, with ``model.closed_form_input`` set to each value ("none": the paper's scan-only
    model, "hessian": the hybrid), so Table 2 compares them on the same data; the configured
    model stays the one the filter uses. ``num_threads`` 0 leaves torch's default.
    ``table_version`` reads the covariances table
    as it was at that Delta version (None: the newest; the version read is logged either way).
    ``target``: what the training and validation scans are fitted to: "all_draws", the table's
    Y over every map draw (the paper's target; Table 2 scores against it), or "filter_draw",
    each scan's Monte Carlo covariance over its trials on the filter's own map (draw 0, from
    the trials table): the error the filter meets, part of which an input computed from that
    map shows (the shifted grids', `neucov.generation.regrid`), where the other draws' maps
    would only blur it.
    """

    seed: int = 0
    epochs: int = Field(30, ge=1)
    batch_size: int = Field(8, ge=1)
    samples_per_epoch: int = Field(0, ge=0)
    sampling: Literal["paper", "tempered", "uniform"] = "paper"
    sampling_gamma: float = Field(0.5, ge=0)
    sampling_uniform_mix: float = Field(0.0, ge=0, le=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    alpha: float = Field(0.1, ge=0)
    beta: float = Field(0.9, ge=0)
    huber_delta: float = Field(1.0, gt=0)
    patience: int = Field(5, ge=1)
    early_stopping: Literal["mean_kl", "median_kl"] = "mean_kl"
    kl_direction: Literal["prediction_to_target", "target_to_prediction"] = "prediction_to_target"
    augment: bool = True
    max_translation_m: float = Field(2.0, ge=0)
    max_yaw_deg: float = Field(180.0, ge=0, le=180)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    num_threads: int = Field(0, ge=0)
    init_from: str | None = None
    table_version: int | None = Field(None, ge=0)
    n_plot_scans: int = Field(3, ge=0)
    pretrain_epochs: int = Field(10, ge=1)
    pretrain_lr: float = Field(1e-3, gt=0)
    pretrain_val_frac: float = Field(0.2, ge=0, lt=1)
    compare_closed_form_inputs: tuple[Literal["none", "hessian", "regrid"], ...] = ()
    target: Literal["all_draws", "filter_draw"] = "all_draws"

    @property
    def augment_spec(self) -> AugmentSpec | None:
        """The training split's augmentation (None when ``augment`` is off)."""
        from neucov.learning.data import AugmentSpec

        return AugmentSpec(self.max_translation_m, self.max_yaw_deg) if self.augment else None

    @property
    def sampling_spec(self) -> SamplingSpec:
        """The sampling law: "paper" is gamma 1 without uniform mix, only "tempered" mixes."""
        from neucov.learning.data import SamplingSpec

        return SamplingSpec(
            self.sampling,
            1.0 if self.sampling == "paper" else self.sampling_gamma,
            self.sampling_uniform_mix if self.sampling == "tempered" else 0.0,
        )
