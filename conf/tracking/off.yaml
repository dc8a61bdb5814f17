# No MLflow at all: outputs stay in the Hydra run directory only.
enabled: false
uri: ""
artifact_root: ""
experiment: ${study}
