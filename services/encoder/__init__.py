"""vlnav encoder service."""
