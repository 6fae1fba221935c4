"""The bottom layer: the store, the errors of every kind, leases, the Ray session,
progress, the code version, and the values every layer parses."""
