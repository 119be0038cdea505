"""vlnav expert service."""
