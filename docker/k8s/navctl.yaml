# navctl training on Kubernetes: a Zenoh router (a Service the others reach),
# the learner (one pod, its run on a persistent volume, resumed when the pod
# restarts) and the actors (a Deployment: scale it with `kubectl scale`).
# The bus is secured with user/password and navctl's access rules; make the
# configs for this cluster's router address and store them as a Secret:
#   navctl zenoh-config --deployment bus/ --router-host navctl-router --listen-host 0.0.0.0
#   kubectl create secret generic navctl-bus --from-file=bus/
#   kubectl apply -f docker/k8s/navctl.yaml
# The image is docker/Dockerfile's, pushed where the cluster pulls from.
apiVersion: v1
kind: Service
metadata:
  name: navctl-router
  labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: 7447, protocol: TCP}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: navctl-router
  labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: router}
    spec:
      containers:
        - name: router
          image: navctl:latest
          args: ["router", "--zenoh-config", "/etc/navctl/router.json5"]
          ports: [{containerPort: 7447, name: zenoh}]
          volumeMounts: [{name: bus, mountPath: /etc/navctl, readOnly: true}]
          resources: {requests: {cpu: 250m, memory: 256Mi}, limits: {cpu: "1", memory: 512Mi}}
      volumes:
        - {name: bus, secret: {secretName: navctl-bus}}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: navctl-runs
  labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: learner}
spec:
  accessModes: [ReadWriteOnce]
  resources: {requests: {storage: 20Gi}}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: navctl-learner
  labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: learner}
spec:
  replicas: 1                 # one learner per run
  strategy: {type: Recreate}  # never two learners on one run folder
  selector:
    matchLabels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: learner}
    spec:
      terminationGracePeriodSeconds: 90   # SIGTERM: finish the update in flight, checkpoint
      containers:
        - name: learner
          image: navctl:latest
          args: ["learner", "up", "--run", "k8s", "--algo", "htaradrq", "--preset", "cpu", "--env", "A,B,C",
                 "--out", "/data/runs/k8s", "--resume-if-any", "--zenoh-config", "/etc/navctl/learner.json5"]
          volumeMounts:
            - {name: bus, mountPath: /etc/navctl, readOnly: true}
            - {name: runs, mountPath: /data/runs}
          resources: {requests: {cpu: "2", memory: 4Gi}, limits: {cpu: "2", memory: 8Gi}}
      volumes:
        - {name: bus, secret: {secretName: navctl-bus}}
        - {name: runs, persistentVolumeClaim: {claimName: navctl-runs}}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: navctl-actors
  labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: actors}
spec:
  replicas: 2                 # each pod runs 3 actor processes, one per scene, and no evaluators
  selector:
    matchLabels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: actors}
  template:
    metadata:
      labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: actors}
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: actors
          image: navctl:latest
          args: ["actors", "--n", "3", "--run", "k8s", "--env", "A,B,C", "--no-evaluators",
                 "--zenoh-config", "/etc/navctl/actor.json5"]
          volumeMounts: [{name: bus, mountPath: /etc/navctl, readOnly: true}]
          resources: {requests: {cpu: "3", memory: 2Gi}, limits: {cpu: "3", memory: 3Gi}}
      volumes:
        - {name: bus, secret: {secretName: navctl-bus}}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: navctl-actors-evaluating
  labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: actors-evaluating}
spec:
  replicas: 1                 # exactly one: 3 actors and one evaluator per scene (the run's curves)
  selector:
    matchLabels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: actors-evaluating}
  template:
    metadata:
      labels: {app.kubernetes.io/name: navctl, app.kubernetes.io/component: actors-evaluating}
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: actors
          image: navctl:latest
          args: ["actors", "--n", "3", "--run", "k8s", "--env", "A,B,C", "--evaluators",
                 "--zenoh-config", "/etc/navctl/actor.json5"]
          volumeMounts: [{name: bus, mountPath: /etc/navctl, readOnly: true}]
          resources: {requests: {cpu: "4", memory: 3Gi}, limits: {cpu: "4", memory: 4Gi}}
      volumes:
        - {name: bus, secret: {secretName: navctl-bus}}
