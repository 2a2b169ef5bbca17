"""The task envs; each module registers its env with :func:`torchsub.envs.registry.register_task`."""
