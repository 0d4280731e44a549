"""The train step shared by every mode, the local single-process loop, checkpoints."""
