# A running MLflow tracking server (see README); MLFLOW_TRACKING_URI overrides the default.
enabled: true
uri: ${oc.env:MLFLOW_TRACKING_URI,http://127.0.0.1:5000}
artifact_root: ""          # the server decides where artifacts go
experiment: ${study}
register: false          # also register every logged controller in the Model Registry (alias best)
sign_key_env: null       # env variable holding a secret: products signed (HMAC), only signed ones looked up
