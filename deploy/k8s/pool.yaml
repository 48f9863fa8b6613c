# miles on Kubernetes with a pool of simulated robots: a StatefulSet of simulators (one pod per
# robot, stable names miles-sim-0.miles-sim, miles-sim-1.miles-sim, …), and one pod with the
# orchestrator and perception (they share the models volume: trained policies are registered
# where perception loads them). The orchestrator's evaluations spread their episodes over every
# robot (docs/orchestrator.md, "A pool of robots").
#   docker build -f deploy/compose/Dockerfile -t <registry>/miles:latest . && docker push ...
#   bash deploy/make-certs.sh deploy/certs miles.<namespace>.svc '*.miles-sim' \
#     '*.miles-sim.<namespace>.svc.cluster.local'        # CA, server certificate, token
#   kubectl create secret generic miles-tls --from-file=deploy/certs/
#   kubectl apply -f deploy/k8s/pool.yaml
#   kubectl port-forward svc/miles 50053 &
#   MILES_CA=deploy/certs/ca.pem MILES_TOKEN=$(cat deploy/certs/token) miles start pipeline --watch
# More robots: raise the StatefulSet's replicas AND add a --robot per pod to the orchestrator
# (it reads its pool at start). Every port that leaves a pod has TLS and the bearer token;
# kubelet's gRPC probes speak plaintext without a token, so probes are TCP.
# Checked by scripts/check_deploy.py against Kubernetes' schemas (kubernetes-validate, strict);
# not applied to a cluster from the development machine.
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
  podManagementPolicy: Parallel   # simulators are independent: start them together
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
kind: PersistentVolumeClaim
metadata: { name: miles-state }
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
      terminationGracePeriodSeconds: 20
      initContainers:
        - name: models
          image: miles:latest
          command: ["sh", "-c", "mkdir -p /state/models /state/data && cp -rn /var/lib/miles/models/. /state/models/"]
          volumeMounts: [{ name: state, mountPath: /state }]
      containers:
        - name: perception
          image: miles:latest
          args: ["miles-perception", "--listen", "127.0.0.1:50052", "--models", "/state/models"]
          # Optional object store (Secret miles-store: MILES_REGISTRY, MILES_STORE, AWS_* …):
          # policies come from there, runs and new versions go there.
          envFrom: [{ secretRef: { name: miles-store, optional: true } }]
          volumeMounts: [{ name: state, mountPath: /state }]
          resources: { requests: { cpu: "2", memory: 1Gi } }
        - name: orchestrator
          image: miles:latest
          args: ["miles-orchestrator", "--listen", "0.0.0.0:50053",
                 "--robot", "miles-sim-0.miles-sim:50051",
                 "--robot", "miles-sim-1.miles-sim:50051",
                 "--perception", "127.0.0.1:50052",
                 "--data", "/state/data", "--models", "/state/models",
                 "--trainer", "/usr/local/bin/miles-trainer",
                 "--tls-cert", "/tls/server.pem", "--tls-key", "/tls/server.key",
                 "--token-file", "/tls/token",
                 "--ca-cert", "/tls/ca.pem", "--client-token-file", "/tls/token"]
          envFrom: [{ secretRef: { name: miles-store, optional: true } }]
          ports: [{ name: orchestrator, containerPort: 50053 }]
          readinessProbe: { tcpSocket: { port: orchestrator } }
          livenessProbe: { tcpSocket: { port: orchestrator }, periodSeconds: 20 }
          volumeMounts: [{ name: state, mountPath: /state }, { name: tls, mountPath: /tls, readOnly: true }]
          resources: { requests: { cpu: "2", memory: 2Gi } }
      volumes:
        - name: state
          persistentVolumeClaim: { claimName: miles-state }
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
