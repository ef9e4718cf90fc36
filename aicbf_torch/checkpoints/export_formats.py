"""The formats a checkpoint exports to (imported by the command line's parser, so no torch here)."""

FORMATS = ("torch-export", "onnx")
"""The export formats: a ``torch.export`` program (``.pt2``) and ONNX (``.onnx``)."""
SUFFIXES = {"torch-export": ".pt2", "onnx": ".onnx"}
"""The conventional file suffix of each format."""

__all__ = ["FORMATS", "SUFFIXES"]
