# Training across hosts, in miniature: a router, the learner and a group of actors,
# each its own container, on a user/password-secured bus with navctl's access rules.
#   docker compose -f docker/compose.yaml up --build
# On real hosts run the same three services on different machines: point the
# learner's and actors' configs at tcp/ROUTER-HOST:7447 (docker/zenoh/*-usrpwd.json5,
# regenerate with `navctl zenoh-config`), and change every password in users.txt
# and in the client configs first.
services:
  router:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: navctl
    command: ["router", "--zenoh-config", "/etc/navctl/router-usrpwd.json5"]
    volumes:
      - ./zenoh/router-usrpwd.json5:/etc/navctl/router-usrpwd.json5:ro
      - ./zenoh/users.txt:/etc/navctl/zenoh-users.txt:ro
    ports: ["7447:7447"]
  learner:
    image: navctl
    depends_on: [router]
    command: ["learner", "up", "--run", "compose", "--algo", "htaradrq", "--preset", "cpu", "--env", "A",
              "--out", "/data/runs/compose", "--zenoh-config", "/etc/navctl/learner.json5"]
    volumes:
      - ./zenoh/learner-usrpwd.json5:/etc/navctl/learner.json5:ro
      - runs:/data/runs
    stop_signal: SIGINT          # finish the update in flight, checkpoint, close the session
    stop_grace_period: 60s
  actors:
    image: navctl
    depends_on: [router]
    command: ["actors", "--n", "2", "--run", "compose", "--env", "A", "--prefix", "compose",
              "--zenoh-config", "/etc/navctl/actor.json5"]
    volumes:
      - ./zenoh/actor-usrpwd.json5:/etc/navctl/actor.json5:ro
    stop_grace_period: 30s
volumes:
  runs: {}
