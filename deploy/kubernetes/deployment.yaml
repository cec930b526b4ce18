# fc4dfs inference server. Replace the image with your registry's build of the Dockerfile.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fc4dfs
  labels:
    app.kubernetes.io/name: fc4dfs
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: fc4dfs
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fc4dfs
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than FC4DFS_DRAIN_GRACE plus the preStop pause, so in-flight streams can finish.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: fc4dfs
          image: fc4dfs:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
          env:
            - name: FC4DFS_ADDR
              value: "0.0.0.0:8080"
            - name: FC4DFS_MODEL
              value: /opt/fc4dfs/models/default
            - name: FC4DFS_WORKERS
              value: "2"
            - name: FC4DFS_QUEUE_DEPTH
              value: "16"
            - name: FC4DFS_MAX_CONCURRENT
              value: "64"
            - name: FC4DFS_LOG_FORMAT
              value: json
            - name: FC4DFS_DRAIN_GRACE
              value: "30"
            # To require an API key on /v1/*, create the secret
            #   kubectl create secret generic fc4dfs-api-key --from-file=api-key=./api-key
            # and uncomment this variable and the volume below.
            # - name: FC4DFS_API_KEY_FILE
            #   value: /var/run/fc4dfs/api-key
            # Neutrals of any topology (`neutral.mesh`) need the ICT Face Model Light, which the
            # image does not ship (MIT, from ICT-FaceKit): put ict_face_light.safetensors in a
            # ConfigMap or volume, uncomment this variable and the `face-model` volume below.
            # Without it such requests get a 422 and everything else works.
            # - name: FC4DFS_FACE_MODEL
            #   value: /var/lib/fc4dfs/ict_face_light.safetensors
            # - name: FC4DFS_FIT_CACHE
            #   value: "32"
          livenessProbe:
            httpGet:
              path: /health
              port: http
            initialDelaySeconds: 5
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 2
            failureThreshold: 30
          lifecycle:
            preStop:
              # Let endpoints drop this pod before SIGTERM stops new connections.
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      #     volumeMounts:
      #       - name: api-key
      #         mountPath: /var/run/fc4dfs
      #         readOnly: true
      #       - name: face-model
      #         mountPath: /var/lib/fc4dfs
      #         readOnly: true
      # volumes:
      #   - name: api-key
      #     secret:
      #       secretName: fc4dfs-api-key
      #   - name: face-model
      #     persistentVolumeClaim:
      #       claimName: fc4dfs-face-model
