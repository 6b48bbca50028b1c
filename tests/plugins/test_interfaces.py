"""The plugin boundary (flamecli/interfaces.py): one error for an unknown setting, defaults
from the declarations alone, the neighbour contract's helpers, no unused registry of
protocols."""
import numpy as np
import pytest

from flamecli import interfaces, plugins
from flamecli.config.params import BadInput
from flamecli.plugins import KINDS, registry


def every_plugin():
    return [(e.kind, e.name) for e in registry().all() if e.ok]


@pytest.mark.parametrize("kind,name", every_plugin())
def test_every_plugin_refuses_an_unknown_setting_with_the_same_error(kind, name):
    cls = registry().get(kind, name).cls
    allowed = ", ".join(p.name for p in cls.params) or "none"
    with pytest.raises(BadInput) as exc:
        registry().create(kind, name, {"no_such_key": 1})
    assert str(exc.value) == f"unknown setting 'no_such_key' for {name}; allowed: {allowed} (see `flame plugins`)"


@pytest.mark.parametrize("kind,name", [k for k in every_plugin() if k[0] in ("thermal", "neighbours", "mapper")])
def test_a_plugin_made_without_settings_takes_its_declared_defaults(kind, name):
    cls = registry().get(kind, name).cls
    made = registry().create(kind, name)
    for p in cls.params:
        if hasattr(made, p.name):
            assert getattr(made, p.name) == p.default, (name, p.name)


def test_a_value_out_of_its_declared_range_is_named():
    with pytest.raises(BadInput, match=r"cg.rtol = 2.0 is out of range"):
        registry().create("thermal", "cg", {"rtol": 2.0})


def test_the_interfaces_live_in_one_module():
    assert not hasattr(plugins, "PROTOCOLS") and not hasattr(interfaces, "PROTOCOLS")
    assert plugins.NeighbourList is interfaces.NeighbourList and plugins.HeatProblem is interfaces.HeatProblem
    assert set(interfaces._REQUIRED_METHODS) == set(KINDS)


def test_contract_helpers():
    pts, radius, n = interfaces.check_query(np.zeros((4, 3), dtype=np.float32), 1, 2)
    assert pts.dtype == np.float64 and pts.flags.c_contiguous and radius == 1.0 and n == 2
    for bad in [(np.zeros((4, 2)), 1.0, 2), (np.zeros((4, 3)), 0.0, 2), (np.zeros((4, 3)), 1.0, 5)]:
        with pytest.raises(ValueError):
            interfaces.check_query(*bad)
    empty = interfaces.empty_list(3)
    assert empty.n_query == 3 and len(empty.indices) == 0 and list(empty.offsets) == [0, 0, 0, 0]
