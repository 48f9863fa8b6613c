# miles past one machine: a pool of simulated robots, perception as its own Deployment (its
# sessions are per client, so it scales out), the orchestrator owning the pool, and training as
# Kubernetes Jobs on GPU nodes. Nothing shares a disk: policies, datasets and runs go through an
# object store (the Secret miles-store), the orchestrator's own state (job records, runs) is on
# its volume.
#   docker build -f deploy/compose/Dockerfile -t <registry>/miles:latest . && docker push ...
#     (for GPU training, an image whose miles-trainer is built with --features cuda or wgpu)
#   bash deploy/make-certs.sh deploy/certs miles-perception '*.miles-sim'
#   kubectl create secret generic miles-tls --from-file=deploy/certs/
#   kubectl create secret generic miles-store --from-literal=MILES_STORE=s3://bucket/miles \
#     --from-literal=MILES_REGISTRY=s3://bucket/miles \
#     --from-literal=AWS_ACCESS_KEY_ID=… --from-literal=AWS_SECRET_ACCESS_KEY=… \
#     --from-literal=AWS_REGION=…
#   kubectl apply -f deploy/k8s/cluster.yaml
#   miles-orchestrator train-job --config deploy/k8s/daemon.json   # the Job a training submits
# The trainer Job is written by the orchestrator (services/orchestrator/src/training/kubernetes.rs)
# from train_executor in the ConfigMap below: one pod, nvidia.com/gpu, the store's Secret as its
# environment, backoffLimit pods that resume from the last epoch's checkpoint in the store.
# Every port that leaves a pod has TLS and the bearer token; kubelet's gRPC probes speak
# plaintext without a token, so probes are TCP. Checked by scripts/check_deploy.py against
# Kubernetes' schemas (strict), with the Job `train-job` prints; not applied to a cluster here.
apiVersion: v1
kind: ServiceAccount
metadata: { name: miles-orchestrator }
---
# What the orchestrator does on the cluster: its training Jobs and their pods' logs.
apiVersion: rbac.authorization.k8s.io/v1
kind: Role
metadata: { name: miles-trainer-jobs }
rules:
  - apiGroups: [batch]
    resources: [jobs]
    verbs: [create, get, list, watch, delete]
  - apiGroups: [""]
    resources: [pods]
    verbs: [get, list, watch]
  - apiGroups: [""]
    resources: [pods/log]
    verbs: [get]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: RoleBinding
metadata: { name: miles-orchestrator-trainer-jobs }
subjects:
  - { kind: ServiceAccount, name: miles-orchestrator }
roleRef: { apiGroup: rbac.authorization.k8s.io, kind: Role, name: miles-trainer-jobs }
---
apiVersion: v1
kind: ConfigMap
metadata: { name: miles-daemon }
data:
  # The orchestrator's job defaults (`miles-orchestrator config` prints every field).
  daemon.json: |
    {
      "train_executor": {
        "kind": "kubernetes",
        "image": "miles:latest",
        "gpus": 1,
        "cpu": "4",
        "memory": "16Gi",
        "secret": "miles-store",
        "node_selector": { "nvidia.com/gpu.present": "true" },
        "backoff_limit": 3
      }
    }
---
apiVersion: v1
kind: Service
metadata: { name: miles-sim }
spec:
  clusterIP: None          # headless: a DNS name per simulator pod
  selector: { app: miles-sim }
  ports:
    - { name: robot, port: 50051 }
---
apiVersion: apps/v1
kind: StatefulSet
metadata: { name: miles-sim }
spec:
  serviceName: miles-sim
  replicas: 2
  podManagementPolicy: Parallel
  selector: { matchLabels: { app: miles-sim } }
  template:
    metadata: { labels: { app: miles-sim } }
    spec:
      terminationGracePeriodSeconds: 10
      containers:
        - name: sim
          image: miles:latest
          args: ["miles-sim", "--listen", "0.0.0.0:50051",
                 "--tls-cert", "/tls/server.pem", "--tls-key", "/tls/server.key",
                 "--token-file", "/tls/token"]
          ports: [{ name: robot, containerPort: 50051 }]
          readinessProbe: { tcpSocket: { port: robot } }
          livenessProbe: { tcpSocket: { port: robot }, periodSeconds: 20 }
          volumeMounts: [{ name: tls, mountPath: /tls, readOnly: true }]
          resources: { requests: { cpu: "1", memory: 512Mi } }
      volumes:
        - name: tls
          secret: { secretName: miles-tls, defaultMode: 0400 }
---
apiVersion: v1
kind: Service
metadata: { name: miles-perception }
spec:
  selector: { app: miles-perception }
  ports:
    - { name: perception, port: 50052 }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: miles-perception }
spec:
  replicas: 2
  selector: { matchLabels: { app: miles-perception } }
  template:
    metadata: { labels: { app: miles-perception } }
    spec:
      terminationGracePeriodSeconds: 10
      initContainers:
        # The feature models ship in the image; policies come from the registry (MILES_REGISTRY).
        - name: models
          image: miles:latest
          command: ["sh", "-c", "cp -rn /var/lib/miles/models/. /models/"]
          volumeMounts: [{ name: models, mountPath: /models }]
      containers:
        - name: perception
          image: miles:latest
          args: ["miles-perception", "--listen", "0.0.0.0:50052", "--models", "/models",
                 "--tls-cert", "/tls/server.pem", "--tls-key", "/tls/server.key",
                 "--token-file", "/tls/token"]
          envFrom: [{ secretRef: { name: miles-store } }]
          ports: [{ name: perception, containerPort: 50052 }]
          readinessProbe: { tcpSocket: { port: perception } }
          livenessProbe: { tcpSocket: { port: perception }, periodSeconds: 20 }
          volumeMounts: [{ name: models, mountPath: /models }, { name: tls, mountPath: /tls, readOnly: true }]
          resources: { requests: { cpu: "2", memory: 1Gi } }
      volumes:
        - name: models
          emptyDir: {}
        - name: tls
          secret: { secretName: miles-tls, defaultMode: 0400 }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: miles-orchestrator-state }
spec:
  accessModes: [ReadWriteOnce]
  resources: { requests: { storage: 20Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: miles }
spec:
  replicas: 1            # one orchestrator owns the pool: never scale this up
  strategy: { type: Recreate }
  selector: { matchLabels: { app: miles } }
  template:
    metadata: { labels: { app: miles } }
    spec:
      serviceAccountName: miles-orchestrator
      terminationGracePeriodSeconds: 20
      containers:
        - name: orchestrator
          image: miles:latest
          args: ["miles-orchestrator", "--listen", "0.0.0.0:50053",
                 "--robot", "miles-sim-0.miles-sim:50051",
                 "--robot", "miles-sim-1.miles-sim:50051",
                 "--perception", "miles-perception:50052",
                 "--data", "/state/data", "--models", "/state/models",
                 "--config", "/etc/miles/daemon.json",
                 "--tls-cert", "/tls/server.pem", "--tls-key", "/tls/server.key",
                 "--token-file", "/tls/token",
                 "--ca-cert", "/tls/ca.pem", "--client-token-file", "/tls/token"]
          # MILES_STORE: every job's run and policy versions, and the trainer pods' exchange.
          envFrom: [{ secretRef: { name: miles-store } }]
          ports: [{ name: orchestrator, containerPort: 50053 }]
          readinessProbe: { tcpSocket: { port: orchestrator } }
          livenessProbe: { tcpSocket: { port: orchestrator }, periodSeconds: 20 }
          volumeMounts:
            - { name: state, mountPath: /state }
            - { name: daemon, mountPath: /etc/miles, readOnly: true }
            - { name: tls, mountPath: /tls, readOnly: true }
          resources: { requests: { cpu: "2", memory: 2Gi } }
      volumes:
        - name: state
          persistentVolumeClaim: { claimName: miles-orchestrator-state }
        - name: daemon
          configMap: { name: miles-daemon }
        - name: tls
          secret: { secretName: miles-tls, defaultMode: 0400 }
---
apiVersion: v1
kind: Service
metadata: { name: miles }
spec:
  selector: { app: miles }
  ports:
    - { name: orchestrator, port: 50053 }
