"""The optimisers of generation and their shared pieces (penalty, best iterate, active set and KKT step)."""
