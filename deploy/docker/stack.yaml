# A paravol cluster as a Docker swarm stack: one coordinator and three
# worker replicas on an overlay network. Build the images first
# (deploy/docker/build.sh; on a multi-node swarm push them to a registry
# every node reaches and change `image:`), then
#
#   docker swarm init                                   # once, if no swarm
#   docker stack deploy -c deploy/docker/stack.yaml paravol
#   paravol workers --coordinator 127.0.0.1:7700
#   docker stack rm paravol
#
# deploy/docker/stack.sh does all of this and checks a job end to end.
#
# Differences from compose.yaml: the workers are one service with replicas
# (`docker service scale paravol_worker=N`); each replica advertises its
# task's name ({{.Task.Name}}, which the swarm's DNS resolves on the overlay
# network) for gRPC and QUIC, so no fixed addresses are needed; health checks
# come from the images (`paravol health` against the container's own port):
# a worker is healthy only once it is registered, and the swarm replaces a
# task that stays unhealthy. The coordinator is published on port
# PARAVOL_PUBLISH (default 7700) of every node through the routing mesh.
#
# Links are plain text for now (PARAVOL_INSECURE with
# PARAVOL_ALLOW_INSECURE_REMOTE: the daemons refuse plain text off loopback
# without it): the overlay network is the trust boundary. Mounting the
# certificates of `paravol cert` as secrets is not wired here yet; across
# real hosts use the TLS procedure of docs/deploy.md.

version: "3.8"

services:
  coordinator:
    image: paravol-coordinator:${PARAVOL_TAG:-latest}
    environment:
      PARAVOL_LISTEN: 0.0.0.0:7700
      # Plain text on the private network (see the note at the top).
      PARAVOL_INSECURE: "true"
      PARAVOL_ALLOW_INSECURE_REMOTE: "true"
      PARAVOL_STATE_DIR: /var/lib/paravol
      PARAVOL_DATA_ROOT: /srv/paravol/data
      PARAVOL_LEASE_MS: "3000"
      PARAVOL_LOG: info
      PARAVOL_LOG_FORMAT: ${PARAVOL_LOG_FORMAT:-text}
    volumes:
      - coordinator-state:/var/lib/paravol
    ports:
      - target: 7700
        published: ${PARAVOL_PUBLISH:-7700}
        protocol: tcp
        mode: ingress
    networks:
      - cluster
    stop_grace_period: 20s
    deploy:
      replicas: 1
      # The job store is SQLite in a local volume: one coordinator, kept on
      # a manager so it comes back on the same node (and volume).
      placement:
        constraints:
          - node.role == manager
      restart_policy:
        condition: on-failure
        delay: 2s

  worker:
    image: paravol-worker:${PARAVOL_TAG:-latest}
    hostname: "worker-{{.Task.Slot}}"
    environment:
      PARAVOL_COORDINATOR: http://coordinator:7700
      PARAVOL_LISTEN_GRPC: 0.0.0.0:7701
      PARAVOL_INSECURE: "true"
      PARAVOL_ALLOW_INSECURE_REMOTE: "true"
      PARAVOL_LISTEN_QUIC: 0.0.0.0:7702
      PARAVOL_ADVERTISE_GRPC: "{{.Task.Name}}:7701"
      PARAVOL_ADVERTISE_QUIC: "{{.Task.Name}}:7702"
      PARAVOL_NAME: "worker-{{.Task.Slot}}"
      PARAVOL_HEARTBEAT_MS: "500"
      PARAVOL_DRAIN_MS: "2000"
      PARAVOL_LOG: info
      PARAVOL_LOG_FORMAT: ${PARAVOL_LOG_FORMAT:-text}
    networks:
      - cluster
    # Longer than PARAVOL_DRAIN_MS: the worker leaves the cluster on SIGTERM.
    stop_grace_period: 10s
    deploy:
      replicas: 3
      restart_policy:
        condition: on-failure
        delay: 2s
      update_config:
        parallelism: 1
        order: stop-first

networks:
  cluster:
    driver: overlay
    attachable: true

volumes:
  coordinator-state:
