"""Deep-PE: a learned pose evaluator (Gao et al., NeurIPS 2024), the only torch.nn code in the package."""

from .deep_pe import Arch, DeepPENet, PairGeometry, RadiusKNN
from .extractor import FPFHExtractor, TwoLevel, farthest_point_sample
from .loss import bce, loss_fn, pose_weights, weighted_bce
from .weights import FORMAT_VERSION, WeightsError, default_weights_path, load_weights, save_weights

__all__ = ["Arch", "DeepPENet", "PairGeometry", "RadiusKNN", "FPFHExtractor", "TwoLevel",
           "farthest_point_sample", "bce", "loss_fn", "pose_weights", "weighted_bce", "FORMAT_VERSION",
           "WeightsError", "default_weights_path", "load_weights", "save_weights", "DeepPEEvaluator"]


def __getattr__(name):
    if name == "DeepPEEvaluator":     # lazy: it pulls in the pipeline structures
        from .evaluator import DeepPEEvaluator

        return DeepPEEvaluator
    raise AttributeError(name)
