"""BRIDGE: Bi-modal Routing for Imitation Data via Gated Experts.

A base diffusion policy learns the task scaffold from handheld (observed-action) data, a small
support expert learns the contact-sensitive phase from teleoperated (desired-action) data, and a
router distilled from kNN pseudo-labels hard-switches between them and their controller gains.
"""

__version__ = "0.1.0"
