"""A simulated CPV vision board that speaks the wire protocol of ``firmware_protocol/SPEC.md`` byte for byte.

The package's modules, each with one job:

* ``device``: ``SimCpvFirmware``, the protocol state machine (a ``sim_backends.links.ByteDevice``);
* ``sensor``: the frame the chip sees at an exposure (scene, render, noise, threshold) and its windows;
* ``output``: the queues of messages towards the link and the bytes on the wire;
* ``cli``: the board made from ``key=value`` strings (``make_device``) and served from the command line
  (``serve``: ``gazeloop sim cpv``, ``python -m sim_backends.cpv_firmware``).

The names other modules use are re-exported here: ``sim_backends.cpv_firmware:make_device`` is the
factory the transports take by name.
"""

from sim_backends.cpv_firmware.cli import (
    OPTIONS,
    make_device,
    parse_options,
    request_priority,
    serve,
    settings_from_options,
)
from sim_backends.cpv_firmware.device import DEFAULT_MAX_FRAME_RATE_HZ, SimCpvFirmware

__all__ = [
    "DEFAULT_MAX_FRAME_RATE_HZ",
    "OPTIONS",
    "SimCpvFirmware",
    "make_device",
    "parse_options",
    "request_priority",
    "serve",
    "settings_from_options",
]
