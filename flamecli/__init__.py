"""flamecli: stable, art-directable particle flames (Tashiro 2021) from the command line.

The Python API (what the ``flame`` command is a thin layer over)::

    from flamecli import load_preset, Simulation
    sim = Simulation(load_preset("default").with_changes(knobs={"height": 0.8}))
    sim.run(200)
    sim.state.x, sim.state.T, sim.size(), sim.report()

Names are imported on first use, so ``import flamecli`` (and ``flame --help``) stays fast.
"""
__version__ = "0.1.0"

_API = {
    "load_preset": ("flamecli.config.presets", "load_preset"),
    "list_presets": ("flamecli.config.presets", "list_presets"),
    "Scene": ("flamecli.config.scene", "Scene"),
    "Simulation": ("flamecli.solver", "Simulation"),
    "registry": ("flamecli.plugins", "registry"),
    "flame_size": ("flamecli.lab.measure", "flame_size"),
    "BadInput": ("flamecli.config.params", "BadInput"),
    "SimulationError": ("flamecli.errors", "SimulationError"),
}

__all__ = ["__version__", *_API]


def __getattr__(name):
    if name in _API:
        import importlib

        module, attr = _API[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'flamecli' has no attribute {name!r}")
