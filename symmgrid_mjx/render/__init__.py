"""Camera output for people: contact sheets and short videos of rendered observations (host side)."""
