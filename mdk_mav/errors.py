"""One exception type for everything the user can fix: the CLI prints it as one line, exit code 2."""


class MdkError(Exception):
    """A problem with the user's input (file, config, model, link) - never a bug in mdk-mav."""


class ConfigError(MdkError):
    pass


class InputError(MdkError):
    """Unreadable or unusable telemetry input."""


class CheckpointError(MdkError):
    pass


class LinkError(MdkError):
    """The live link cannot be opened, or no autopilot answered in time."""


class SimDiverged(MdkError):
    """The simulated vehicle left any sane envelope (a bad scenario or controller setting)."""
