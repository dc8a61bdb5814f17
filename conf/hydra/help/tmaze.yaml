# --help of a stage: what it does (hydra.help.header of conf/<stage>.yaml), the real choices
# of every config group, and the composed config.
app_name: tmaze-${stage}
header: ${hydra.help.app_name}
footer: |-
  Examples: python -m pipelines.${stage} env=B robot=sensors3 seed=1
            python -m pipelines.${stage} -m env=A,B hydra/launcher=joblib   (a sweep)
  Results go to outputs/${stage}/<time>/ and to MLflow (docs/tracking.md); --hydra-help shows Hydra's own options.
template: |-
  ${hydra.help.header}

  == Choices: group=option ==
  $APP_CONFIG_GROUPS

  == Config: override any key (env.horizon=60); unknown keys are refused ==
  $CONFIG
  ${hydra.help.footer}
