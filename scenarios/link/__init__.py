"""The link between the stations: the impairment model, the seam the runtimes use, the emulator process."""
