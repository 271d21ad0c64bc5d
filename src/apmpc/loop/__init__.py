"""The networked loop: what crosses the network (protocol, wire), the plant and controller
nodes, channels, the ledger, propagation of the plant, the Strategy contract, and the
simulator that wires them together."""
