"""The onnxruntime runtime shared by the ROS node and the offline evaluator (numpy, opencv, onnxruntime)."""
from .anchor_filter import AnchorFilter, AnchorFilterConfig
from .covariance import CovarianceConfig
from .depth_match import DepthMatch, DepthMatchConfig
from .fusion import Fusion, FusionConfig
from .localizer import Localizer, StepResult
from .photometric import PhotometricConfig, PhotometricMatch
from .roll_filter import RollFilter, RollFilterConfig
from .wall_align import WallAlign, WallAlignConfig
from .preprocess import ImageError, decode_compressed, decode_raw, fov_mask, prepare_image

__all__ = ["AnchorFilter", "AnchorFilterConfig", "CovarianceConfig", "DepthMatch", "DepthMatchConfig", "Fusion", "FusionConfig", "Localizer", "PhotometricConfig", "PhotometricMatch", "RollFilter", "RollFilterConfig", "StepResult", "WallAlign", "WallAlignConfig", "ImageError", "decode_compressed", "decode_raw",
           "fov_mask", "prepare_image"]
