# No MLflow at all: outputs stay in the Hydra run directory only.
enabled: false
uri: ""
artifact_root: ""
experiment: ${study}
register: false          # also register every logged controller in the Model Registry (alias best)
sign_key_env: null       # env variable holding a secret: products signed (HMAC), only signed ones looked up
