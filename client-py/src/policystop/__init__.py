"""policystop: runtime safety monitor for imitation policies on caregiving robots."""

__version__ = "0.1.0"
