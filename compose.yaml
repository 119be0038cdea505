# The vlnav cluster: one router, scalable sim workers and encoders, the expert, a recorder, the learner, the
# student and the evaluator, all in client mode to the router by name (no multicast, explicit endpoints).
#
#   docker/fetch-wheels.sh && docker compose build        # once (docs/deployment.md: no Docker Hub)
#   docker compose up                                      # a whole experiment; exits when the report is written
#   VLNAV_SIMS=4 docker compose up --scale sim=4 --scale encoder=2
#
# The experiment runs in stages that follow each other through depends_on:
#   collect   sim (xVLNAV_SIMS) driven by the expert, encoder(s) embed every frame, the recorder writes MCAP;
#             `collect` (vlnav evaluate --embedded never) waits until every demonstration episode has ended
#   train     vlnav learner train on the recording, once the recorder has closed its files
#   evaluate  the student (and the expert, on the same unseen seeds) drive eval-sim / expert-sim workers;
#             evaluate-student / evaluate-expert collect the episodes
#   report    Markdown + JSON + plots under runs/<run>/report; then every long-running service stops
# Stages hand over through marker files in the run directory (docker/entrypoint.sh VLNAV_STOP_FILE and
# VLNAV_DONE_FILE), so `docker compose up` ends by itself with exit code 0.
#
# Settings (environment or an .env file beside this file): VLNAV_RUN, VLNAV_MODEL, VLNAV_SIMS, VLNAV_EVAL_SIMS,
# VLNAV_ENVS, VLNAV_TRAIN_EPISODES, VLNAV_EVAL_EPISODES, VLNAV_EPOCHS, VLNAV_PROFILE, VLNAV_EXPERT_POLICY,
# VLNAV_SIM_TASK (one --task override for every sim), VLNAV_PROTO + VLNAV_ZENOH_CONFIG (TLS/auth, see
# docs/deployment.md), VLNAV_IMAGE, VLNAV_BASE_IMAGE, VLNAV_ROUTER_PORT, VLNAV_SECRETS_DIR, VLNAV_DOCKER_SOCKET.
version: "3.9"

x-vlnav: &vlnav
  image: ${VLNAV_IMAGE:-vlnav:latest}
  init: true                      # reap children, forward SIGTERM to the entry point
  # Room for zenoh's shared-memory pools (Docker's default /dev/shm is 64 MB). Each container has its own IPC
  # namespace, so frames cross containers over the router's TCP links; sharing memory between containers
  # would need a shared IPC namespace (ipc: host, or ipc: "service:<name>"), left off so that a restarted
  # container never depends on another one's namespace.
  shm_size: "1gb"
  volumes:
    - runs:/data/runs
    - models:/data/models
    - ${VLNAV_SECRETS_DIR:-./docker/secrets}:/run/vlnav:ro   # zenoh TLS files, if any (docker/make-secrets.sh)
  environment: &env
    VLNAV_MODE: client
    VLNAV_CONNECT: ${VLNAV_PROTO:-tcp}/router:7447
    VLNAV_RUN: ${VLNAV_RUN:-cluster}
    VLNAV_ZENOH_CONFIG: ${VLNAV_ZENOH_CONFIG:-}
    VLNAV_LOG_LEVEL: ${VLNAV_LOG_LEVEL:-info}
    VLNAV_STOP_FILE: /data/runs/${VLNAV_RUN:-cluster}/.done
    HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}
  healthcheck: &health
    test: ["CMD", "python3", "/usr/local/bin/healthcheck.py"]
    interval: 15s
    timeout: 25s
    retries: 30
    start_period: 20s
  depends_on: &after_router
    router:
      condition: service_healthy

x-oneshot: &oneshot
  <<: *vlnav
  healthcheck:
    disable: true
  restart: "no"

services:
  # Clears the markers of an earlier run with the same name, so the stages below wait for this run's.
  init:
    image: ${VLNAV_IMAGE:-vlnav:latest}
    build:
      context: .
      args:
        BASE_IMAGE: ${VLNAV_BASE_IMAGE:-debian:bookworm-slim}
    entrypoint: ["sh", "-c"]
    command: ["mkdir -p /data/runs/${VLNAV_RUN:-cluster} && cd /data/runs/${VLNAV_RUN:-cluster} && rm -rf .collected .trained .done demos bc report && echo ready"]
    volumes:
      - runs:/data/runs
    restart: "no"

  router:
    <<: *vlnav
    command: ["router", "--listen", "${VLNAV_PROTO:-tcp}/0.0.0.0:7447", "--run", "${VLNAV_RUN:-cluster}"]
    environment:
      <<: *env
      VLNAV_SERVICE: router
      VLNAV_CONNECT: ${VLNAV_PROTO:-tcp}/localhost:7447   # its own health check asks itself
    ports:
      - "${VLNAV_ROUTER_PORT:-7447}:7447"  # other hosts' routers and clients join here (docs/deployment.md)
    depends_on:
      init:
        condition: service_completed_successfully

  # --- services of the whole run ----------------------------------------------------------------------
  encoder:
    <<: *vlnav
    command: ["encoder", "--run", "${VLNAV_RUN:-cluster}", "--model", "${VLNAV_MODEL:-tiny-siglip}",
              "--id", "enc{replica}", "--device", "cpu"]
    environment:
      <<: *env
      VLNAV_SERVICE: encoder
    restart: on-failure

  # Same encoder on an NVIDIA GPU: `docker compose --profile gpu up --scale encoder=0`. Needs an image with a
  # CUDA torch (docs/deployment.md: build with TORCH_SOURCE=index TORCH_INDEX=.../cu124).
  encoder-gpu:
    <<: *vlnav
    profiles: ["gpu"]
    image: ${VLNAV_GPU_IMAGE:-vlnav-gpu:latest}
    command: ["encoder", "--run", "${VLNAV_RUN:-cluster}", "--model", "${VLNAV_MODEL:-tiny-siglip}",
              "--id", "gpu{replica}", "--device", "cuda", "--dtype", "float16"]
    environment:
      <<: *env
      VLNAV_SERVICE: encoder
    restart: on-failure
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  expert:
    <<: *vlnav
    command: ["expert", "serve", "--run", "${VLNAV_RUN:-cluster}", "--policy", "${VLNAV_EXPERT_POLICY:-pursuit}",
              "--id", "expert{replica}"]
    environment:
      <<: *env
      VLNAV_SERVICE: expert
    restart: on-failure

  # Restarts sim/encoder/... containers killed or stopped from outside (Docker's restart policies never do):
  # `docker compose --profile self-heal up`. Needs the Docker socket; stop it first when tearing down
  # (`docker compose stop watchdog`), or it restarts what `down` stops.
  watchdog:
    image: ${VLNAV_IMAGE:-vlnav:latest}
    profiles: ["self-heal"]
    entrypoint: ["python3", "/usr/local/bin/watchdog.py"]
    user: root                      # the Docker socket belongs to root
    volumes:
      - runs:/data/runs
      - ${VLNAV_DOCKER_SOCKET:-/var/run/docker.sock}:/var/run/docker.sock
    environment:
      VLNAV_STOP_FILE: /data/runs/${VLNAV_RUN:-cluster}/.done
      VLNAV_WATCH_SERVICES: sim,encoder,expert,recorder,student,eval-sim,expert-sim
    restart: "no"
    depends_on:
      router:
        condition: service_healthy

  # --- stage 1: demonstrations ---------------------------------------------------------------------
  recorder:
    <<: *vlnav
    command: ["record", "--run", "${VLNAV_RUN:-cluster}", "--out", "/data/runs/${VLNAV_RUN:-cluster}/demos",
              "--resume"]   # restart: on-failure continues the recording in its folder (docs/recording.md)
    environment:
      <<: *env
      VLNAV_SERVICE: recorder
      VLNAV_STOP_FILE: /data/runs/${VLNAV_RUN:-cluster}/.collected   # closes its files when collection ends
    restart: on-failure

  # Scalable: VLNAV_SIMS=N docker compose up --scale sim=N (each replica runs episodes i, i+N, ...).
  sim:
    <<: *vlnav
    command: ["sim", "--run", "${VLNAV_RUN:-cluster}", "--driver", "expert", "--profile", "${VLNAV_PROFILE:-paper}",
              "--episodes", "${VLNAV_TRAIN_EPISODES:-24}", "--seed", "${VLNAV_TRAIN_SEED:-0}",
              "--num-envs", "${VLNAV_ENVS:-4}", "--worker-index", "{replica}", "--num-workers", "${VLNAV_SIMS:-2}",
              "--task", "${VLNAV_SIM_TASK:-prompt_style=spatial}", "--wait-for", "evaluator/expert",
              "--id", "sim{replica}-{boot}"]
    environment:
      <<: *env
      VLNAV_SERVICE: sim
    restart: "on-failure:5"         # a crashed worker comes back and reruns its share (same episodes, same seeds)
    deploy:
      replicas: ${VLNAV_SIMS:-2}
    depends_on:
      encoder:
        condition: service_healthy
      expert:
        condition: service_healthy
      recorder:
        condition: service_healthy

  collect:
    <<: *oneshot
    command: ["evaluate", "--run", "${VLNAV_RUN:-cluster}", "--driver", "expert", "--embedded", "never",
              "--episodes", "${VLNAV_TRAIN_EPISODES:-24}", "--seed", "${VLNAV_TRAIN_SEED:-0}",
              "--profile", "${VLNAV_PROFILE:-paper}", "--timeout-s", "${VLNAV_STAGE_TIMEOUT_S:-3600}",
              "--json", "/data/runs/${VLNAV_RUN:-cluster}/collect.json", "--log-level", "info"]
    environment:
      <<: *env
      VLNAV_DONE_FILE: /data/runs/${VLNAV_RUN:-cluster}/.collected

  # --- stage 2: behaviour cloning -----------------------------------------------------------------------
  train:
    <<: *oneshot
    command: ["learner", "train", "--data", "/data/runs/${VLNAV_RUN:-cluster}/demos",
              "--out", "/data/runs/${VLNAV_RUN:-cluster}/bc", "--epochs", "${VLNAV_EPOCHS:-30}",
              "--profile", "${VLNAV_PROFILE:-paper}", "--no-progress"]
    environment:
      <<: *env
      VLNAV_STOP_FILE: ""
    depends_on:
      recorder:
        condition: service_completed_successfully

  # --- stage 3: evaluation on unseen seeds, student and expert paired ------------------------------------
  student:
    <<: *vlnav
    command: ["student", "--run", "${VLNAV_RUN:-cluster}", "--checkpoint", "/data/runs/${VLNAV_RUN:-cluster}/bc",
              "--id", "student{replica}"]
    environment:
      <<: *env
      VLNAV_SERVICE: student
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
      train:
        condition: service_completed_successfully

  eval-sim:
    <<: *vlnav
    command: ["sim", "--run", "${VLNAV_RUN:-cluster}", "--driver", "student", "--eval",
              "--profile", "${VLNAV_PROFILE:-paper}", "--episodes", "${VLNAV_EVAL_EPISODES:-20}",
              "--seed", "${VLNAV_EVAL_SEED:-1000}", "--num-envs", "${VLNAV_ENVS:-4}", "--worker-index", "{replica}",
              "--num-workers", "${VLNAV_EVAL_SIMS:-1}", "--id", "eval{replica}-{boot}",
              "--task", "${VLNAV_SIM_TASK:-prompt_style=spatial}", "--wait-for", "evaluator/student"]
    environment:
      <<: *env
      VLNAV_SERVICE: sim
    restart: on-failure
    deploy:
      replicas: ${VLNAV_EVAL_SIMS:-1}
    depends_on:
      student:
        condition: service_healthy
      encoder:
        condition: service_healthy

  # The expert on the same evaluation episodes (state only: no rendering), for the paired comparison.
  expert-sim:
    <<: *vlnav
    command: ["sim", "--run", "${VLNAV_RUN:-cluster}", "--driver", "expert", "--eval", "--obs-mode", "state",
              "--profile", "${VLNAV_PROFILE:-paper}", "--episodes", "${VLNAV_EVAL_EPISODES:-20}",
              "--seed", "${VLNAV_EVAL_SEED:-1000}", "--num-envs", "${VLNAV_ENVS:-4}", "--id", "xeval0-{boot}",
              "--task", "${VLNAV_SIM_TASK:-prompt_style=spatial}", "--wait-for", "evaluator/expert"]
    environment:
      <<: *env
      VLNAV_SERVICE: sim
    restart: on-failure
    depends_on:
      expert:
        condition: service_healthy
      train:
        condition: service_completed_successfully

  evaluate-student:
    <<: *oneshot
    command: ["evaluate", "--run", "${VLNAV_RUN:-cluster}", "--driver", "student", "--embedded", "never",
              "--episodes", "${VLNAV_EVAL_EPISODES:-20}", "--seed", "${VLNAV_EVAL_SEED:-1000}",
              "--profile", "${VLNAV_PROFILE:-paper}", "--timeout-s", "${VLNAV_STAGE_TIMEOUT_S:-3600}",
              "--json", "/data/runs/${VLNAV_RUN:-cluster}/eval_student.json", "--log-level", "info"]
    depends_on:
      train:
        condition: service_completed_successfully

  evaluate-expert:
    <<: *oneshot
    command: ["evaluate", "--run", "${VLNAV_RUN:-cluster}", "--driver", "expert", "--embedded", "never",
              "--episodes", "${VLNAV_EVAL_EPISODES:-20}", "--seed", "${VLNAV_EVAL_SEED:-1000}",
              "--profile", "${VLNAV_PROFILE:-paper}", "--timeout-s", "${VLNAV_STAGE_TIMEOUT_S:-3600}",
              "--json", "/data/runs/${VLNAV_RUN:-cluster}/eval_expert.json", "--log-level", "info"]
    depends_on:
      train:
        condition: service_completed_successfully

  # --- stage 4: the report; its .done marker stops every long-running service -----------------------------
  report:
    <<: *oneshot
    entrypoint: ["python3", "/usr/local/bin/cluster_report.py"]
    command: ["/data/runs/${VLNAV_RUN:-cluster}"]
    environment:
      <<: *env
      VLNAV_MODEL: ${VLNAV_MODEL:-tiny-siglip}
      VLNAV_PROFILE: ${VLNAV_PROFILE:-paper}
      VLNAV_EXPERT_POLICY: ${VLNAV_EXPERT_POLICY:-pursuit}
    depends_on:
      evaluate-student:
        condition: service_completed_successfully
      evaluate-expert:
        condition: service_completed_successfully

volumes:
  runs: {}
  models: {}
