"""nss package."""
