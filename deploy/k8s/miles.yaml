# miles on Kubernetes: one pod with the simulator, perception and the orchestrator (they share
# the models volume and talk over localhost), a PVC for models + data, a Service for clients.
#   docker build -f deploy/compose/Dockerfile -t <registry>/miles:latest . && docker push ...
#   bash deploy/make-certs.sh deploy/certs miles.<namespace>.svc   # CA, certificates, token
#   kubectl create secret generic miles-tls --from-file=deploy/certs/
#   kubectl apply -f deploy/k8s/miles.yaml
#   kubectl port-forward svc/miles 50053 &
#   MILES_CA=deploy/certs/ca.pem MILES_TOKEN=$(cat deploy/certs/token) miles start pipeline --watch
# The simulator and perception listen on the pod's loopback (zero-config, unreachable from
# outside the pod); the orchestrator serves the cluster with TLS and the bearer token. kubelet's
# gRPC probes speak plaintext without a token, so its readiness is a TCP probe.
# With a real arm: drop the sim container and point --robot at the arm's RobotControl driver.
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
  replicas: 1            # one orchestrator owns the robot: never scale this up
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
        - name: sim
          image: miles:latest
          args: ["miles-sim", "--listen", "127.0.0.1:50051"]
          resources: { requests: { cpu: "1" } }
        - name: perception
          image: miles:latest
          args: ["miles-perception", "--listen", "127.0.0.1:50052", "--models", "/state/models"]
          volumeMounts: [{ name: state, mountPath: /state }]
          resources: { requests: { cpu: "1", memory: 1Gi } }
        - name: orchestrator
          image: miles:latest
          args: ["miles-orchestrator", "--listen", "0.0.0.0:50053",
                 "--robot", "127.0.0.1:50051", "--perception", "127.0.0.1:50052",
                 "--data", "/state/data", "--models", "/state/models",
                 "--trainer", "/usr/local/bin/miles-trainer",
                 "--tls-cert", "/tls/server.pem", "--tls-key", "/tls/server.key",
                 "--token-file", "/tls/token"]
          readinessProbe: { tcpSocket: { port: 50053 } }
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
