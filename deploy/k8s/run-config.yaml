# What run the learner starts (or resumes, when the run folder exists on its volume). The
# configs are the image's /etc/maskrl/configs; MASKRL_RUN_DIR is MASKRL_OUT/<curriculum>-
# <method>-s<seed>, the folder the learner makes.
apiVersion: v1
kind: ConfigMap
metadata:
  name: maskrl-run
  labels:
    app.kubernetes.io/name: maskrl
data:
  MASKRL_CONFIG: /etc/maskrl/configs/procgen.toml
  MASKRL_METHOD: mask-lc
  MASKRL_SEED: "86"
  MASKRL_OUT: /var/lib/maskrl/runs
  MASKRL_RUN_DIR: /var/lib/maskrl/runs/procgen-mask-lc-s86
  RUST_LOG: info
