"""The slave station: the slave robot, its environment and the switching controller."""
