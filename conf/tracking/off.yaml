# No MLflow at all: outputs stay in the Hydra run directory only.
enabled: false
uri: ""
artifact_root: ""
experiment: ${study}
register: false          # also register every logged controller in the Model Registry (alias best)
