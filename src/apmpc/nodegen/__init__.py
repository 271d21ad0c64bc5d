"""The plant node in portable C, generated from a scenario (``apmpc codegen-node``).

:func:`generate_node` writes the C99 sources of the plant side of a scenario's loop: the core
``apmpc_node.c`` (no heap, no OS calls; the node of :mod:`apmpc.loop.plant_node` behind the
envelope of :mod:`apmpc.net.secure` and the wire format of :mod:`apmpc.loop.wire`), SHA-256
and HMAC-SHA256, the generated ``apmpc_config.h``, the CasADi-generated model and
``node_posix.c`` with a Makefile (``make -C DIR`` builds ``DIR/apmpc-node``, the C twin of
``apmpc plant``).  See docs/guide/microcontroller.md.
"""

from .generate import NodeSpec, generate_node, node_spec

__all__ = ["NodeSpec", "generate_node", "node_spec"]
