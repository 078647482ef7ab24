# Training across hosts, in miniature: a router, the learner and a group of actors,
# each its own container, on a user/password-secured bus with navctl's access rules.
#   podman-compose -f docker/compose.yaml up --build      (or docker compose ...)
# `down` then `up` again resumes the run from its volume (--resume-if-any).
# On real hosts run the same three services on different machines (drop the
# learner's --local-actors there: it leaves cores to actors on its host): point the
# learner's and actors' configs at tcp/ROUTER-HOST:7447 (docker/zenoh/*-usrpwd.json5,
# regenerate with `navctl zenoh-config`), and change every password in users.txt
# and in the client configs first.
x-navctl: &navctl
  build: {context: .., dockerfile: docker/Dockerfile}
  image: navctl
services:
  router:
    <<: *navctl
    command: ["router", "--zenoh-config", "/etc/navctl/router-usrpwd.json5"]
    volumes:
      - ./zenoh/router-usrpwd.json5:/etc/navctl/router-usrpwd.json5:ro
      - ./zenoh/users.txt:/etc/navctl/zenoh-users.txt:ro
    ports: ["127.0.0.1:${NAVCTL_ROUTER_PORT:-7447}:7447"]   # the host's side: loopback only
  learner:
    <<: *navctl
    depends_on: [router]
    command: ["learner", "up", "--run", "compose", "--algo", "htaradrq", "--preset", "cpu", "--env", "A",
              "--out", "/data/runs/compose", "--resume-if-any", "--zenoh-config", "/etc/navctl/learner.json5",
              "--local-actors", "3"]   # the actors service's 2 actors and its evaluator share this host's cores
    volumes:
      - ./zenoh/learner-usrpwd.json5:/etc/navctl/learner.json5:ro
      - runs:/data/runs
    stop_signal: SIGINT          # finish the update in flight, checkpoint, close the session
    stop_grace_period: 60s
  actors:
    <<: *navctl
    depends_on: [router]
    command: ["actors", "--n", "2", "--run", "compose", "--env", "A", "--prefix", "compose",
              "--zenoh-config", "/etc/navctl/actor.json5"]
    volumes:
      - ./zenoh/actor-usrpwd.json5:/etc/navctl/actor.json5:ro
    stop_grace_period: 30s
volumes:
  runs: {}
