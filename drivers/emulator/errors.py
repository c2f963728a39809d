"""The emulator's exceptions, in a module of their own: the mechanism is compiled (mypyc), and
compiled classes cannot subclass RuntimeError."""


class MechanismError(RuntimeError):
    """The mechanism was driven where it cannot go (out of reach or into a leg singularity)."""


class EmulatorFault(RuntimeError):
    """A drive was configured in a way the emulator cannot represent."""
