"""Pure functions on arrays (no Flax state), each tested alone."""
