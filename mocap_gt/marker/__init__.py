"""marker layer."""
