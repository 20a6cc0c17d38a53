"""Errors the command line turns into one clear line and exit status 2."""


class BenchError(Exception):
    """A usage or input error: the message says what is wrong and how to fix it."""


class CalibrationError(BenchError):
    """The calibration table is malformed."""


class DatasetError(BenchError):
    """A dataset is unknown, malformed or does not match the geometry."""


class ParameterError(BenchError):
    """A plug-in parameter is unknown, of the wrong type or out of range."""
