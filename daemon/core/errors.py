"""Errors raised by the core for bad parameters or inputs (never for numerical conditions,
which are reported as validity flags)."""


class ParameterError(ValueError):
    """A parameter value is out of its accepted range. The message names the parameter."""

    def __init__(self, name: str, value: object, accepted: str) -> None:
        super().__init__(f"parameter {name!r} = {value!r} is invalid; accepted: {accepted}")
        self.name = name
        self.value = value
        self.accepted = accepted
