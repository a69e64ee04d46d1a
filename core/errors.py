"""The core's one exception for bad input, shared by every module that validates what arrives."""


class InputError(ValueError):
    """Malformed input to the core: the message says what arrived and what was expected."""
