"""The actor side: the actor loop and the supervisor that spawns and restarts
actor processes (see DESIGN.md)."""
