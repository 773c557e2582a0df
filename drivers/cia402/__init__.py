"""CANopen CiA 402 pan-tilt heads: ``can://INTERFACE/CHANNEL?...`` addresses.

One module per job: ``settings`` (the rig file's ``CanHeadConfig``),
``units`` (rad <-> counts), ``address`` (the address grammar -> python-can
Bus kwargs), ``busload`` (worst-case bus load), ``emcy`` (EMCY decoding),
``statemachine`` (the CiA 402 drive states and the walk between them),
``dictionary`` (the objects used and the configuration plan), ``bus`` (one
bus shared by the heads on it) and ``head`` (``Cia402Head`` and the registry
factory ``open_can_head``).
"""
