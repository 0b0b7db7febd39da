"""TREND as a library: the whole algorithm of the paper, pure and in-process.

Nothing in this package touches the network, a web server or threads. The services in
``services/`` are thin shells that feed the objects defined here.
"""

import os

# Transparent huge pages for torch's large CPU buffers (read once, at torch's first allocation):
# a reward minibatch's (K, 38400, 256) activations are ~60 MB each, above malloc's mmap threshold,
# so without them every layer's output pays ~15k page faults (a reward epoch ran 1.25x longer).
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

__version__ = "0.1.0"
