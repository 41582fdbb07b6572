"""Code generation: one simplified, CSE'd function description, one printer per backend."""
