"""vlnav sim worker: steps the shared MuJoCo env (common.env) and publishes observation batches."""
