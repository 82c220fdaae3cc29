"""tags layer."""
