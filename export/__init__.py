"""The torch side of Sparse4D-edge: the Sparse4Dv3 model, checkpoint loading and ONNX export."""
from .checkpoint import CheckpointError, LoadReport, load_checkpoint
from .config import CLASS_NAMES, Sparse4DConfig
from .engine import TorchEngine
from .model import Sparse4D, build_model

__all__ = ["CLASS_NAMES", "CheckpointError", "LoadReport", "Sparse4D", "Sparse4DConfig", "TorchEngine",
           "build_model", "load_checkpoint"]
