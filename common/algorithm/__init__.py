"""The algorithm's shared half: its definition (switches, presets, Table
III), the networks, acting (the T-frame window and master/sub switching),
the episode loop of serial training and actors, and checkpoints."""
