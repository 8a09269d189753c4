# The evaluator: evaluates every task on each eval point's pinned snapshot, keeps the
# results store on a volume of its own, and answers queries (`maskrl query
# maskrl-evaluator:50052 tasks`). Restarted, it neither loses nor repeats an eval point.
apiVersion: v1
kind: Service
metadata:
  name: maskrl-evaluator
  labels:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: evaluator
spec:
  selector:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: evaluator
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
    - name: metrics
      port: 9465
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: maskrl-evaluator
  labels:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: evaluator
spec:
  serviceName: maskrl-evaluator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: maskrl
      app.kubernetes.io/component: evaluator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: maskrl
        app.kubernetes.io/component: evaluator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9465"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        fsGroup: 65532
      containers:
        - name: evaluator
          image: registry.example.internal/maskrl:0.1
          command:
            - /bin/sh
            - -c
            - >-
              exec /usr/local/bin/maskrl evaluator --learner maskrl-learner:50051
              --store /var/lib/maskrl/results/results.sqlite --listen 0.0.0.0:50052
              --metrics-listen 0.0.0.0:9465 --patience-s 600
          envFrom:
            - configMapRef:
                name: maskrl-run
          env:
            - name: MASKRL_TOKEN
              valueFrom:
                secretKeyRef:
                  name: maskrl-token
                  key: token
            - name: MASKRL_TLS_CA
              value: /etc/maskrl/tls/ca.crt
            - name: MASKRL_TLS_CERT
              value: /etc/maskrl/tls/tls.crt
            - name: MASKRL_TLS_KEY
              value: /etc/maskrl/tls/tls.key
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9465
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "1"
              memory: 4Gi
          readinessProbe:
            exec:
              command: ["/usr/local/bin/maskrl", "health", "127.0.0.1:50052", "--service",
                        "maskrl.v1.Evaluator", "--tls-ca", "/etc/maskrl/tls/ca.crt",
                        "--tls-domain", "maskrl-evaluator"]
            periodSeconds: 10
            timeoutSeconds: 6
          livenessProbe:
            exec:
              command: ["/usr/local/bin/maskrl", "health", "127.0.0.1:50052",
                        "--tls-ca", "/etc/maskrl/tls/ca.crt", "--tls-domain", "maskrl-evaluator"]
            initialDelaySeconds: 60
            periodSeconds: 20
            timeoutSeconds: 6
            failureThreshold: 3
          volumeMounts:
            - name: results
              mountPath: /var/lib/maskrl/results
            - name: tls
              mountPath: /etc/maskrl/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: maskrl-tls
  volumeClaimTemplates:
    - metadata:
        name: results
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
