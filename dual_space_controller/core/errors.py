"""The package's exception hierarchy."""


class DscError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(DscError, ValueError):
    """A parameter (from YAML, the command line or a parameter service) is invalid.

    The message names the parameter, its value and the rule it breaks.
    """

    def __init__(self, name: str, value: object, rule: str) -> None:
        self.name = name
        self.value = value
        self.rule = rule
        super().__init__(f"parameter '{name}' = {value!r}: {rule}")


class MeasurementError(DscError, ValueError):
    """A measurement has the wrong shape or non-finite values where finite ones are required."""


class ConfigWarning(UserWarning):
    """A parameter is accepted but worth saying (the message names it and why it is accepted)."""
