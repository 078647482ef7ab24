"""What more than one side of navctl needs: the simulator (sim/), the
algorithm's shared half (algorithm/), the wire (wire/), evaluation, the run
folder, and small shared rules (threads, limits, atomic files, figures)."""
