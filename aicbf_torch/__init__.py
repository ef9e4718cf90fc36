"""aicbf-torch: NN adaptive observers and adaptive interplay control barrier functions in PyTorch."""

__version__ = "0.1.0"
