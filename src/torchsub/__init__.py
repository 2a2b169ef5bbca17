"""torchsub: PyTorch-native RL for underwater vehicles, from batched simulation to ArduSub.

The layers, each a subpackage, import one way only (``tests/test_layers.py``):
``torchsub.cli`` → :mod:`torchsub.deploy` → :mod:`torchsub.policies` → :mod:`torchsub.envs` →
:mod:`torchsub.perception`. Importing ``torchsub`` imports none of them; ``from torchsub import envs`` does.
"""

__version__ = "0.1.0"
