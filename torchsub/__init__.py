"""The ``torchsub`` command line (thin: it calls into envs/, policies/, ...)."""

__version__ = "0.1.0"
