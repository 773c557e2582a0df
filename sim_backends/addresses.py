"""The simulator's device addresses, ``sim://board/VIEW`` and ``sim://head/VIEW`` (and the
``sim+...://`` ones), parsed and checked without building anything: loading a rig file checks
them (``drivers.registry``) and must not import the renderer's compiled kernels."""

from __future__ import annotations

from drivers.errors import ConfigurationError
from drivers.registry import DeviceAddress, DeviceContext
from sim_backends.settings import SimSettings


def view_name(address: DeviceAddress, kind: str, context: DeviceContext) -> str:
    """The view a simulated ``kind`` ("board", "head") address names; ``ConfigurationError`` if it
    is not one, takes options, or names another view than the context's."""
    what, sep, view = address.target.partition("/")
    if address.scheme.partition("+")[0] != "sim" or what != kind or not sep or not view or "/" in view:
        raise ConfigurationError(
            f"{address.text!r} is not a sim {kind} address: expected sim://{kind}/<view>"
        )
    if address.options:
        raise ConfigurationError(f"{address.text!r}: sim:// addresses take no options")
    if view != context.name:
        raise ConfigurationError(
            f"{address.text!r}: names view {view!r} but is configured for {context.name!r}"
        )
    return view


def check_sim_board(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``sim://board/<view>``: the address and its settings, building nothing."""
    view_name(address, "board", context)
    context.settings_as(SimSettings, "sim")


def check_sim_head(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``sim://head/<view>``: the address and its settings, building nothing."""
    view_name(address, "head", context)
    context.settings_as(SimSettings, "sim")
