"""Robot adapters: mock (simulated tabletop), franka (franky), kinova (Kortex API)."""
