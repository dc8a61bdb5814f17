# Embedded MLflow store: a SQLite database and artifacts under the project's mlruns/ folder.
enabled: true
uri: sqlite:///mlruns/mlflow.db
artifact_root: mlruns/artifacts
experiment: ${study}
register: false          # also register every logged controller in the Model Registry (alias best)
sign_key_env: null       # env variable holding a secret: products signed (HMAC), only signed ones looked up
