# The run both the learner and the actors read (/etc/dpail/config/run.toml): here a short Maze2d
# medium run, every field not named at its default (configs/ has the paper's tasks; paste one
# in, keeping `transport = "grpc"`: actors in other pods cannot share the learner's memory).
apiVersion: v1
kind: ConfigMap
metadata:
  name: dpail-run
  labels:
    app.kubernetes.io/name: dpail
data:
  run.toml: |
    [demos]
    env = "maze2d-medium-v1"
    episodes = 15

    [model]
    obs_dim = 4
    act_dim = 2
    horizon = 16
    dim = 16
    dim_mults = [1, 2, 4]
    steps = 20

    [learner]
    iterations = 12
    transitions_per_iteration = 1200
    updates_per_iteration = 40
    batch_size = 64
    warm_start_steps = 0
    checkpoint_every = 1
    shm = false
    seed = 0

    [actor]
    transport = "grpc"
    num_envs = 4
    subtrajectory_len = 50

    [eval]
    every = 0
