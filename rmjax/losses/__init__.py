"""Pure, jit-able loss functions of both stages (paper equations 4-6 and 10-13).

``rmjax.losses.pretrain``: stage-1 feature-prediction, inverse-dynamics and masked-present
losses. ``rmjax.losses.monitor``: stage-2 Temporal SFT losses. Both reduce with the NaN-safe
masked means of ``rmjax.losses.common``.
"""

from rmjax.losses.monitor import (
    MonitorLossWeights,
    binary_cross_entropy,
    monitor_objective,
    overlap_loss,
    phase_cross_entropy,
    readout_weights,
    supervised_loss,
    within_window_loss,
)
from rmjax.losses.pretrain import (
    feature_distance,
    feature_prediction_loss,
    inverse_dynamics_loss,
    layer_norm_no_affine,
    masked_prediction_loss,
    pretrain_objective,
)

__all__ = [
    "MonitorLossWeights",
    "binary_cross_entropy",
    "feature_distance",
    "feature_prediction_loss",
    "inverse_dynamics_loss",
    "layer_norm_no_affine",
    "masked_prediction_loss",
    "monitor_objective",
    "overlap_loss",
    "phase_cross_entropy",
    "pretrain_objective",
    "readout_weights",
    "supervised_loss",
    "within_window_loss",
]
