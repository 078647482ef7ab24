"""Field deployment: pilot, MAVLink vehicle bridge, simulated vehicle, safety
layer and export (see DESIGN.md)."""
