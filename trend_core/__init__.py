"""TREND as a library: the whole algorithm of the paper, pure and in-process.

Nothing in this package touches the network, a web server or threads. The services in
``services/`` are thin shells that feed the objects defined here.
"""

__version__ = "0.1.0"
