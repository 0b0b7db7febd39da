# docker compose up                       one host: router, learner, labeller, 2 explore actors, 1 eval actor
# docker compose up --scale actor=8       more explore actors
# TREND_LABELLER_MODE=human docker compose up    annotators at http://localhost:8080
# Other hosts: see README "Multi-host" (actors connect to tcp/<router-host>:7447).
name: trend

x-trend: &trend
  image: ${TREND_IMAGE:-trend:latest}
  build:
    context: .
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  volumes:
    - runs:/runs
  environment: &trend-env
    TREND_RUN: ${TREND_RUN:-compose}
    TREND_BUS__MODE: client
    TREND_BUS__CONNECT: '["tcp/router:7447"]'
    TREND_CONFIG: /app/configs/${TREND_CONFIG_NAME:-quickstart.toml}
    MUJOCO_GL: egl

services:
  router:
    # The official Zenoh router, the same 1.x release as the eclipse-zenoh Python binding.
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./docker/zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    healthcheck:
      # the image's shell is busybox: ask the REST plugin (port 8000), else probe the protocol port
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8000/@/router/local || nc -z 127.0.0.1 7447"]
      interval: 10s
      timeout: 5s
      retries: 5

  learner:
    <<: *trend
    command: ["trend", "learner", "--run-dir", "/runs/${TREND_RUN:-compose}"]
    # On `docker compose stop` the learner lets a reward round in training finish, then writes its
    # final checkpoint (replay included): Docker's default 10 s would kill it half-way.
    stop_grace_period: 2m
    environment:
      <<: *trend-env
      TREND_ROLE: learner
    depends_on:
      router:
        condition: service_healthy

  labeller:
    <<: *trend
    command: ["trend", "labeller", "--run-dir", "/runs/${TREND_RUN:-compose}"]
    environment:
      <<: *trend-env
      TREND_LABELLER__MODE: ${TREND_LABELLER_MODE:-scripted}
      TREND_LABELLER__VLM__MODEL: ${TREND_VLM_MODEL:-gemini-2.5-flash}
      TREND_LABELLER__HUMAN__HOST: 0.0.0.0     # inside the container; the port mapping decides exposure
      TREND_LABELLER__HUMAN__TOKENS_FILE: /run/secrets/annotator_tokens
      TREND_ROLE: labeller
      GEMINI_API_KEY_FILE: /run/secrets/gemini_api_key
    secrets:
      - gemini_api_key
      - annotator_tokens
    ports:
      - "127.0.0.1:8080:8080"  # annotators on this host; put a TLS proxy in front to open it wider
    depends_on:
      router:
        condition: service_healthy

  actor:
    <<: *trend
    command: ["trend", "actor"]
    environment:
      <<: *trend-env
      TREND_ACTOR__ROLE: explore
      TREND_ACTOR__ID: auto          # the container's hostname: unique per replica
      TREND_ROLE: explore
    deploy:
      replicas: 2
    depends_on:
      learner:
        condition: service_healthy

  eval-actor:
    <<: *trend
    command: ["trend", "actor"]
    environment:
      <<: *trend-env
      TREND_ACTOR__ROLE: eval
      TREND_ACTOR__ID: eval-0
      TREND_ROLE: eval
    depends_on:
      learner:
        condition: service_healthy

secrets:
  gemini_api_key:
    file: ${GEMINI_API_KEY_FILE:-./docker/no-gemini-key}
  annotator_tokens:
    file: ${ANNOTATOR_TOKENS_FILE:-./docker/annotator-tokens.example}

volumes:
  runs:
