"""Controller firmware: the adaptive fuzzy dead-zone compensating control law, pure and I/O-free."""
