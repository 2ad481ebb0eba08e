"""Errors a user can cause. The CLI turns each into one line on stderr and exit code 2."""


class SRMavError(Exception):
    """Base class of every error that is the user's input, not a bug."""


class ConfigError(SRMavError):
    """A configuration or model that cannot be flown: unknown keys, bad numbers, an unstable design."""


class UsageError(SRMavError):
    """A bad command-line value (unknown governor, negative seed, ...)."""


class BackendError(SRMavError):
    """The engine that runs many jobs cannot: Ray missing, a cluster unreachable, a worker lost."""
