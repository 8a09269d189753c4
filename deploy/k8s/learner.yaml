# The learner: one pod holding the mask bank, its run folder on a volume of its own (the
# checkpoint survives the pod). A restarted pod resumes the run from its checkpoint; actors
# and the evaluator reconnect by themselves.
apiVersion: v1
kind: Service
metadata:
  name: maskrl-learner
  labels:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: maskrl-learner
  labels:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: learner
spec:
  serviceName: maskrl-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: maskrl
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: maskrl
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        fsGroup: 65532
      terminationGracePeriodSeconds: 30
      containers:
        - name: learner
          image: registry.example.internal/maskrl:0.1
          command:
            - /bin/sh
            - -c
            # --threads matches the CPU request: a learner counting on a core it was not
            # given waits for it on every pass.
            - >-
              if [ -f "$MASKRL_RUN_DIR/config.toml" ]; then
              exec /usr/local/bin/maskrl learner --resume "$MASKRL_RUN_DIR" --listen 0.0.0.0:50051
              --external-evaluator --metrics-listen 0.0.0.0:9464 --threads 4;
              else
              exec /usr/local/bin/maskrl learner "$MASKRL_CONFIG" --method "$MASKRL_METHOD"
              --seed "$MASKRL_SEED" --out "$MASKRL_OUT" --listen 0.0.0.0:50051
              --external-evaluator --metrics-listen 0.0.0.0:9464 --threads 4;
              fi
          envFrom:
            - configMapRef:
                name: maskrl-run
          env:
            - name: MASKRL_TOKEN
              valueFrom:
                secretKeyRef:
                  name: maskrl-token
                  key: token
            - name: MASKRL_TLS_CERT
              value: /etc/maskrl/tls/tls.crt
            - name: MASKRL_TLS_KEY
              value: /etc/maskrl/tls/tls.key
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              cpu: "4"
              memory: 16Gi
          # The gRPC health service, over the pod's own TLS (kubelet's built-in gRPC probe
          # speaks no TLS): SERVING once the learner serves.
          startupProbe:
            exec:
              command: ["/usr/local/bin/maskrl", "health", "127.0.0.1:50051", "--service",
                        "maskrl.v1.Learner", "--tls-ca", "/etc/maskrl/tls/ca.crt",
                        "--tls-domain", "maskrl-learner"]
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            exec:
              command: ["/usr/local/bin/maskrl", "health", "127.0.0.1:50051", "--service",
                        "maskrl.v1.Learner", "--tls-ca", "/etc/maskrl/tls/ca.crt",
                        "--tls-domain", "maskrl-learner"]
            periodSeconds: 10
            timeoutSeconds: 6
          livenessProbe:
            exec:
              command: ["/usr/local/bin/maskrl", "health", "127.0.0.1:50051",
                        "--tls-ca", "/etc/maskrl/tls/ca.crt", "--tls-domain", "maskrl-learner"]
            periodSeconds: 20
            timeoutSeconds: 6
            failureThreshold: 3
          volumeMounts:
            - name: runs
              mountPath: /var/lib/maskrl/runs
            - name: tls
              mountPath: /etc/maskrl/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: maskrl-tls
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
