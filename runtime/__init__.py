"""The torch-free Sparse4D-edge runtime: numpy, onnxruntime and OpenCV only."""
from .instance_bank import InstanceBank, InstanceBankConfig
from .rig import Camera, Rig
from .session import Frame, Result, Session

__all__ = ["Camera", "Frame", "InstanceBank", "InstanceBankConfig", "Result", "Rig", "Session"]
