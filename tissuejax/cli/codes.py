"""Exit codes of every ``tissuejax`` command (the list with their meaning: :mod:`tissuejax.cli`)."""

EXIT_OK, EXIT_BAD_SCENE, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 2, 3, 130

EXIT_HAPTIC_LOOP = 4  #: tissuejax haptic: a loop thread or the physics process failed

EXIT_FILESYSTEM = 5  #: an output that cannot be written (module docstring)


__all__ = ["EXIT_OK", "EXIT_BAD_SCENE", "EXIT_DIVERGED", "EXIT_INTERRUPTED", "EXIT_HAPTIC_LOOP", "EXIT_FILESYSTEM"]
