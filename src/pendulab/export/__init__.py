"""Controllers for the rig: C, MATLAB/Simulink, ONNX, NumPy and PyTorch exports of a
policy file, and the import of the paper's PyTorch ``state_dict``."""

from pendulab.export.core import FORMATS, export_file, export_policy, formula, import_torch

__all__ = ["FORMATS", "export_file", "export_policy", "formula", "import_torch"]
