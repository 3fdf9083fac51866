# dycot serve on Kubernetes: stateless workers behind a Service, tenants from a Secret, the
# module store on a shared volume (ReadWriteMany) so every replica serves every stored reward
# (or drop the volume for a per-worker cache: rewards are then per replica; use session
# affinity). Readiness and liveness on /v1/health. Limits follow the sandbox: up to
# compile_workers compiles of up to 1.5 GiB each, plus 64 MiB per running reward instance.
# The image: build it (deploy/Dockerfile), push it to your registry and name it below; a fixed
# tag with IfNotPresent never pulls `latest` from a public registry by surprise. /metrics needs
# its own token: put the SHA-256 of one into serve.toml (`dycot serve hash-token <token>`).
apiVersion: v1
kind: Secret
metadata:
  name: dycot-tenants
stringData:
  tenants.toml: |
    [[tenant]]
    name = "lab"
    # dycot serve hash-token <token>
    token_sha256 = "REPLACE_WITH_THE_HEX_SHA256_OF_THE_TOKEN"
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: dycot-serve
data:
  serve.toml: |
    compile_workers = 2
    max_in_flight = 256
    job_workers = 1
    drain_timeout_s = 30
    metrics_token_sha256 = "REPLACE_WITH_THE_HEX_SHA256_OF_THE_METRICS_TOKEN"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dycot-serve
spec:
  replicas: 2
  selector:
    matchLabels: {app: dycot-serve}
  template:
    metadata:
      labels: {app: dycot-serve}
    spec:
      terminationGracePeriodSeconds: 40   # drain_timeout_s plus margin: SIGTERM drains
      containers:
        - name: dycot
          image: registry.example.com/dycot-serve:0.1.0   # your registry and tag
          imagePullPolicy: IfNotPresent
          args: ["--config", "/etc/dycot-config/serve.toml"]
          securityContext:
            allowPrivilegeEscalation: false   # the jail sets no_new_privs itself too
            seccompProfile: {type: RuntimeDefault}  # no unshare(2): TCP is cut by Landlock (doctor says so)
          ports: [{containerPort: 8080, name: http}]
          readinessProbe:
            httpGet: {path: /v1/health, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /v1/health, port: http}
            periodSeconds: 20
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}   # 2 compiles x 1.5 GiB + instances
          volumeMounts:
            - {name: tenants, mountPath: /etc/dycot, readOnly: true}
            - {name: config, mountPath: /etc/dycot-config, readOnly: true}
            - {name: store, mountPath: /data}
      volumes:
        - name: tenants
          secret: {secretName: dycot-tenants}
        - name: config
          configMap: {name: dycot-serve}
        - name: store
          persistentVolumeClaim: {claimName: dycot-store}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dycot-store
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 10Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: dycot-serve
spec:
  selector: {app: dycot-serve}
  ports: [{port: 80, targetPort: http}]
