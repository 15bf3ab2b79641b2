"""The simulated two-cart plant, its exact steps, and simulated rigs that differ from the model."""
