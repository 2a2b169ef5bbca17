"""One factory for every task/model combination: :func:`make`.

>>> import envs
>>> env = envs.make("waypoint", model="bluerov2_4dof", batch_size=[256])
>>> td = env.rollout(10)

Model options (``frame=``, ``parameters=``, ``disturbance=``, ``current=``,
...) and task options (``preset=``, ``reward=``, ``max_steps=``, ...) are
both passed as keyword overrides; each goes to whichever accepts it, and a
keyword neither accepts is an error that names it.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Callable, Sequence

import torch

import importlib
import pkgutil

from .vehicles.base import VehicleModel
from .vehicles.bluerov2_4dof import BlueROV2_4DOF
from .vehicles.bluerov2_6dof import BlueROV2_6DOF

__all__ = ["make", "make_model", "MODELS", "TASKS", "SPECS", "TaskSpec", "task_spec", "list_models", "list_tasks",
           "register_task"]

#: vehicle model name -> class (a frozen dataclass of its options)
MODELS: dict[str, type[VehicleModel]] = {
    BlueROV2_4DOF.name: BlueROV2_4DOF,
    BlueROV2_6DOF.name: BlueROV2_6DOF,
}
#: task name -> env class taking ``(model, batch_size, device, **options)``; filled by :func:`register_task`
TASKS: dict[str, Callable[..., object]] = {}
#: task name -> its :class:`TaskSpec`; filled by :func:`register_task` (the one list of tasks: everything reads it)
SPECS: dict[str, "TaskSpec"] = {}
#: tasks tied to one vehicle of their own (not a :data:`MODELS` entry); options go to the task
OWN_MODEL_TASKS: dict[str, str] = {}


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What the tools know about a task, declared once, beside its env, in its own module of :mod:`torchsub.envs.tasks`.

    ``cfg`` below is any object with the task's option names as attributes (the training config,
    :class:`torchsub.policies.configs.EnvConfig`, is one); this layer reads it without importing it.
    """

    name: str
    env_class: type
    #: config options only this task (and others listing them) accepts; set for another task, they are an error
    options: tuple[str, ...] = ()
    #: ``cfg -> {env keyword: value}``: the env's task options from a validated config
    env_options: Callable[[object], dict] = lambda cfg: {}
    #: names of the classic controllers that can drive it (:mod:`torchsub.policies.baselines`)
    baselines: tuple[str, ...] = ()
    #: ``(rollout [B, T], base env) -> dict`` of figures beyond the generic episode metrics
    metrics: Callable[[object, object], dict] | None = None
    #: evaluation overrides (config options) ``torchsub eval`` may change for this task
    eval_options: tuple[str, ...] = ()
    #: None when its policies export to the MAVLink runner, else the one-line reason they do not
    export_refusal: str | None = None
    #: the vehicle model it flies when it has its own (not a :data:`MODELS` entry)
    own_model: str | None = None
    #: training defaults per vehicle model: ``{model: {"frames": {algo: n}, algo: {field: value}}}``;
    #: a ``(model, preset)`` key lays its own entries over the model's for that preset (:meth:`defaults_for`)
    train_defaults: dict = dataclasses.field(default_factory=dict)

    def defaults_for(self, model: str, preset: str | None = None) -> dict:
        """The training defaults of ``model``, with its ``(model, preset)`` entry laid over them."""
        base = self.train_defaults.get(model, {})
        over = self.train_defaults.get((model, preset), {})
        return {k: {**base.get(k, {}), **over.get(k, {})} for k in (*base, *(k for k in over if k not in base))}


def register_task(name: str, **spec):
    """Class decorator: register a task env under ``name``, with its :class:`TaskSpec` fields as keywords."""

    def decorate(cls):
        if name in TASKS and TASKS[name] is not cls:
            raise ValueError(f"task {name!r} is registered twice ({TASKS[name].__name__}, {cls.__name__})")
        TASKS[name] = cls
        SPECS[name] = TaskSpec(name=name, env_class=cls, **spec)
        if SPECS[name].own_model is not None:
            OWN_MODEL_TASKS[name] = SPECS[name].own_model
        return cls

    return decorate


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of task ``name``, with a one-line error naming the known tasks for an unknown one."""
    if name not in SPECS:
        raise ValueError(f"unknown task {name!r}; known: {list_tasks()}")
    return SPECS[name]


def _discover_tasks() -> None:
    # every module of envs.tasks registers its env on import: adding a task is adding its module
    from . import tasks

    for info in pkgutil.iter_modules(tasks.__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"{tasks.__name__}.{info.name}")


def list_models() -> list[str]:
    return sorted(MODELS)


def list_tasks() -> list[str]:
    return sorted(TASKS)


def _model_options(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls) if f.init}


def make_model(model: str | VehicleModel = "bluerov2_4dof", **options) -> VehicleModel:
    """A vehicle model by name with its dataclass options."""
    if isinstance(model, VehicleModel):
        if options:
            return dataclasses.replace(model, **options)
        return model
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; known: {list_models()}")
    cls = MODELS[model]
    unknown = set(options) - _model_options(cls)
    if unknown:
        raise ValueError(f"model {model!r} has no option(s) {sorted(unknown)}; options: {sorted(_model_options(cls))}")
    return cls(**options)


def make(
    task: str = "waypoint",
    *,
    model: str | VehicleModel = "bluerov2_4dof",
    batch_size: Sequence[int] | int = (1,),
    device: torch.device | str | None = None,
    **overrides,
):
    """Build the TorchRL env for ``task`` on ``model``.

    Args:
        task: a name in :data:`TASKS` (``"waypoint"``, ``"pipeline"``).
        model: a name in :data:`MODELS` or a model instance.
        batch_size: vehicles stepped together (int or shape).
        device: ``"cpu"``, ``"cuda"``, ...
        **overrides: model options and task options (see module docstring).
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {list_tasks()}")
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    if task in OWN_MODEL_TASKS:  # the paper's AUV: its options (rho, radius, ...) are task options
        if model not in ("bluerov2_4dof", OWN_MODEL_TASKS[task]):  # the default model name means "not given"
            raise ValueError(f"task {task!r} flies its own vehicle {OWN_MODEL_TASKS[task]!r}, not {model!r}")
        return TASKS[task](batch_size, device, **overrides)
    cls = MODELS.get(model) if isinstance(model, str) else type(model)
    if cls is None:
        raise ValueError(f"unknown model {model!r}; known: {list_models()}")
    model_keys = _model_options(cls)
    if "mode" in overrides and "mode" not in model_keys:
        raise ValueError(f"mode= is ArduSub's flight mode of the 6-DOF BlueROV2 (model='bluerov2_6dof'); "
                         f"model {cls.name!r} has no autopilot layer")
    # ``compile`` is TorchRL's constructor keyword of every env (envs.tasks.base.TaskEnv.compile)
    task_keys = set(inspect.signature(TASKS[task].__init__).parameters) - {"self", "model", "batch_size", "device"} | {"compile"}
    unknown = set(overrides) - model_keys - task_keys
    if unknown:
        raise ValueError(
            f"unknown option(s) {sorted(unknown)} for task {task!r} on model {cls.name!r}; "
            f"model options: {sorted(model_keys)}; task options: {sorted(task_keys)}"
        )
    vehicle = make_model(model, **{k: v for k, v in overrides.items() if k in model_keys})
    return TASKS[task](vehicle, batch_size, device, **{k: v for k, v in overrides.items() if k in task_keys})


_discover_tasks()
