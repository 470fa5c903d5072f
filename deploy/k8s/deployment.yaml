# One replica: SQLite has one writer; the data volume is ReadWriteOnce.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cardiofuse
  labels:
    app.kubernetes.io/name: cardiofuse
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: cardiofuse
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cardiofuse
    spec:
      # longer than CARDIOFUSE_SHUTDOWN_GRACE_MS so running jobs finish or are released
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: cardiofuse
          image: cardiofuse:latest
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
          env:
            - name: CARDIOFUSE_BIND
              value: "0.0.0.0:8080"
            - name: CARDIOFUSE_DATA_DIR
              value: /data
            # binding beyond loopback needs authentication (docs/security.md):
            # static tokens (`kubectl exec deploy/cardiofuse -- cardiofuse tokens
            # create --tenant T --role R`), or oidc with the issuer and audience
            # TLS terminates at the ingress here (plain HTTP inside the cluster);
            # without one, mount a Secret and set CARDIOFUSE_TLS_CERT/_KEY
            # (deploy/compose.yaml shows that way)
            - name: CARDIOFUSE_AUTH
              value: static
            # - name: CARDIOFUSE_AUTH
            #   value: oidc
            # - name: CARDIOFUSE_OIDC_ISSUER
            #   value: https://idp.example/realms/hospital
            # - name: CARDIOFUSE_OIDC_AUDIENCE
            #   value: cardiofuse
            - name: CARDIOFUSE_LOG_FORMAT
              value: json
            - name: CARDIOFUSE_MAX_CONCURRENT_JOBS
              value: "1"
            - name: CARDIOFUSE_SHUTDOWN_GRACE_MS
              value: "30000"
          volumeMounts:
            - name: data
              mountPath: /data
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: cardiofuse-data
