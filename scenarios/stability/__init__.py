"""Stability of the loop: the paper's certificate, the exact period map, delay margins, gains.

And the ``certify`` command that reports them.
"""
