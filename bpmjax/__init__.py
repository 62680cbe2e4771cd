"""bpmjax: differentiable beam-particle DEM for rock fracture, on JAX.

The public API (docs/python-api.md); the folders are the layers (README, "Architecture"):

* core: ``engine`` (init, step, rollout, advance), ``build_model``, ``make_params``, ``Group``,
  ``critical_time_step``, the data types ``Spec``, ``Topology``, ``Params``, ``State``, ``Measure``;
* errors: ``Error`` (the error-code table), ``InputError`` (bad input), ``SimulationError`` (a run stopped);
* scenes: ``Plan`` and ``build`` (the one builder), the UCS test (``load_config``, ``build_ucs``,
  ``candidate_params``, ``record``, ``run_ucs``, ``summarize``), ``ucs_metrics``;
* io: ``parse_scene``, ``build_scene`` (scene files), ``RunWriter`` (run.h5);
* packing: ``pack``, ``read_specimen``, ``write_specimen``, ``bond_pairs``;
* host: ``run`` (chunks of jitted steps with the checks between them).

Importing bpmjax changes no global JAX setting (x64, platform): that is the caller's choice.
"""
__version__ = "0.1.0"

# name -> module: imported on first use (PEP 562), so ``import bpmjax`` and ``bpmjax --help`` stay light
_API = {
    "engine": "bpmjax.core.engine", "Group": "bpmjax.core.build", "build_model": "bpmjax.core.build",
    "make_params": "bpmjax.core.build", "Error": "bpmjax.core.errors", "InputError": "bpmjax.core.errors",
    "SimulationError": "bpmjax.core.errors", "Measure": "bpmjax.core.model", "Params": "bpmjax.core.model",
    "Spec": "bpmjax.core.model", "State": "bpmjax.core.model", "Topology": "bpmjax.core.model",
    "critical_time_step": "bpmjax.core.timestep", "run": "bpmjax.host.runner", "RunWriter": "bpmjax.io.output",
    "build_scene": "bpmjax.io.scene", "parse_scene": "bpmjax.io.scene", "bond_pairs": "bpmjax.packing.bonding",
    "pack": "bpmjax.packing.specimen", "read_specimen": "bpmjax.packing.specimen",
    "write_specimen": "bpmjax.packing.specimen", "ucs_metrics": "bpmjax.scenes.metrics", "Plan": "bpmjax.scenes.plan",
    "build": "bpmjax.scenes.plan", "build_ucs": "bpmjax.scenes.ucs", "candidate_params": "bpmjax.scenes.ucs",
    "load_config": "bpmjax.scenes.ucs", "record": "bpmjax.scenes.ucs", "run_ucs": "bpmjax.scenes.ucs",
    "summarize": "bpmjax.scenes.ucs",
}
__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        module = importlib.import_module(_API[name])
        return module if module.__name__.rsplit(".", 1)[-1] == name else getattr(module, name)
    raise AttributeError(f"module 'bpmjax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_API))
