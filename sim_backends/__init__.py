"""Everything that pretends to be hardware: scene, renderer, CPV emulator, simulated heads."""
