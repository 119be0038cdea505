"""vlnav recorder service."""
