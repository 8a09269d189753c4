# Actors: `replicas` is the actor count. They join and leave at will, so
# `kubectl scale deployment/maskrl-actor --replicas=64` works while the run goes on. Each
# acts on one core (its CPU request); ProcGen needs the image's libenv.so, nothing else.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: maskrl-actor
  labels:
    app.kubernetes.io/name: maskrl
    app.kubernetes.io/component: actor
spec:
  replicas: 16
  selector:
    matchLabels:
      app.kubernetes.io/name: maskrl
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: maskrl
        app.kubernetes.io/component: actor
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
      terminationGracePeriodSeconds: 10
      containers:
        - name: actor
          image: registry.example.internal/maskrl:0.1
          command:
            - /bin/sh
            - -c
            - >-
              exec /usr/local/bin/maskrl actor --learner maskrl-learner:50051
              --name "$POD_NAME" --patience-s 600
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RUST_LOG
              value: info
            - name: MASKRL_TOKEN
              valueFrom:
                secretKeyRef:
                  name: maskrl-token
                  key: token
            - name: MASKRL_TLS_CA
              value: /etc/maskrl/tls/ca.crt
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          volumeMounts:
            - name: ca
              mountPath: /etc/maskrl/tls
              readOnly: true
      volumes:
        - name: ca
          secret:
            secretName: maskrl-tls
            items:
              - key: ca.crt
                path: ca.crt
