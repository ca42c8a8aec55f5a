"""powerbeam plant: the Rig interface, emulated rigs and the plant service."""
