# A KubeRay RayCluster for `dycot run --executor ray` (docs/ray.md). Its image is
# deploy/Dockerfile's `ray-worker` stage (Ray 2.61.0 and the dycot binary, no compilers):
#
#   docker build -f deploy/Dockerfile --target ray-worker -t REGISTRY/dycot-ray:latest .
#   kubectl create secret generic dycot-ray-token --from-literal=auth_token="$(openssl rand -hex 16)"
#   kubectl apply -f deploy/ray/raycluster.yaml
#   kubectl port-forward svc/dycot-ray-head-svc 8265:8265
#   RAY_AUTH_TOKEN=... dycot run --env cartpole --executor ray --ray-address http://127.0.0.1:8265
#
# Every training is one Ray job reserving `cpus_per_training` CPUs (1 by default: a training
# steps its envs on one thread), so a node with `num-cpus: N` runs N trainings at once; 8
# candidates per iteration fill 8 CPUs. The head runs no trainings (num-cpus 0).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: dycot-ray
spec:
  rayVersion: "2.61.0"
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
      disable-usage-stats: "true"
    template:
      spec:
        containers:
          - name: ray-head
            image: REGISTRY/dycot-ray:latest
            env:
              - { name: RAY_AUTH_MODE, value: token }
              - name: RAY_AUTH_TOKEN
                valueFrom: { secretKeyRef: { name: dycot-ray-token, key: auth_token } }
            ports:
              - { containerPort: 6379, name: gcs-server }
              - { containerPort: 8265, name: dashboard }
            resources:
              requests: { cpu: "1", memory: 2Gi }
              limits: { cpu: "1", memory: 2Gi }
  workerGroupSpecs:
    - groupName: trainers
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams:
        num-cpus: "4"
        disable-usage-stats: "true"
      template:
        spec:
          containers:
            - name: ray-worker
              image: REGISTRY/dycot-ray:latest
              env:
                - { name: RAY_AUTH_MODE, value: token }
                - name: RAY_AUTH_TOKEN
                  valueFrom: { secretKeyRef: { name: dycot-ray-token, key: auth_token } }
              resources:
                requests: { cpu: "4", memory: 4Gi }
                limits: { cpu: "4", memory: 4Gi }
