"""Device drivers, the simulated rig, the Multiview type, ring buffer and recorder/reader."""
