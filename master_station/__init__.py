"""The master station: the operator and the master robot."""
