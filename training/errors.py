"""Training's error types, importable without torch (the CLI maps them to exit code 2)."""


class TrainError(RuntimeError):
    """A run that cannot start or continue (bad folder, incompatible or damaged checkpoint)."""


class ExportError(RuntimeError):
    """An exported policy that does not match the trained network."""
