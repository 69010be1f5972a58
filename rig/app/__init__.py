"""The application layer, on top of every other: the ``rigd`` CLI, its commands, the daemon that
wires the stages, the rig file (which composes each component's own config), signals and
sd_notify. Nothing below (``rig.*`` foundation, ``capture``, ``calibration``, ``online``)
imports from here."""
