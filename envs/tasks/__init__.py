"""The task envs; each module registers its env with :func:`envs.registry.register_task`."""
