"""Control side of bcr-torch."""
