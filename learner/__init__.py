"""The learner side: replay buffers, HTARADrQ updates, rate limiting, weight
publication, checkpoints and metrics (see DESIGN.md)."""
