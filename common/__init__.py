"""What more than one side of navctl needs: scenes, the environment, and
(later) networks, presets and the wire protocol."""
