"""The torch-free Sparse4D-edge runtime: numpy, onnxruntime and OpenCV only."""

from ._custom_ops import custom_op_library
from ._version import __version__ as __version__
from .backends import AUTO, MODES, Mode
from .default_model import default_model_dir
from .engine import Engine
from .errors import InputError, Sparse4DError
from .instance_bank import InstanceBank, InstanceBankConfig
from .protocols import InferenceEngine
from .rig import Camera, Rig
from .session import RESET_BACKWARDS, RESET_GAP, Frame, Result, Session

__all__ = [
    "AUTO",
    "MODES",
    "RESET_BACKWARDS",
    "RESET_GAP",
    "Camera",
    "Engine",
    "Frame",
    "InferenceEngine",
    "InputError",
    "InstanceBank",
    "InstanceBankConfig",
    "Mode",
    "Result",
    "Rig",
    "Session",
    "Sparse4DError",
    "custom_op_library",
    "default_model_dir",
]
