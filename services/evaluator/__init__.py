"""vlnav evaluator service."""
