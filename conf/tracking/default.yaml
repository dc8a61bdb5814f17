# The default store: $MLFLOW_TRACKING_URI when it is set (a server, another database), else
# the embedded SQLite store of tracking=sqlite. Choosing tracking=sqlite|server|off wins.
enabled: true
uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///mlruns/mlflow.db}
artifact_root: ""        # SQLite: artifacts/ beside the database (mlruns/artifacts); servers decide
experiment: ${study}
register: false          # also register every logged controller in the Model Registry (alias best)
sign_key_env: null       # env variable holding a secret: products signed (HMAC), only signed ones looked up
