# Envoy as the gRPC-aware L7 proxy in front of the replicas (docker-compose.yml).
# gRPC: HTTP/2 to each replica, per-request (per-stream) round robin, active grpc.health.v1 checks
# and outlier ejection, so a lost replica leaves the pool within seconds; a client whose stream
# died resumes its session (same session_id) on whichever replica the next stream lands.
# REST: HTTP/1.1 round robin with /readyz health checks.
#
# Limits: what this proxy enforces, and what the app enforces itself (docs/security.md lists
# every limit with its default). The app never relies on the proxy: each one also holds with
# clients that reach a replica directly.
#   Envoy (here)                                   the app (STRM_* settings)
#   request headers within 10 s                    http_header_timeout_s = 10 (REST), grpc_handshake_timeout_s = 10
#     (request_headers_timeout)
#   idle downstream connections closed             http_keepalive_timeout_s = 5 (REST),
#     (common_http_protocol_options.idle_timeout)  grpc_max_connection_idle_s = 300, grpc keepalive pings
#   a stream with no bytes either way for          - (a stream may pause between frames; the app's
#     stream_idle_timeout is reset                   session_idle_ttl_s ends sessions nobody streams to)
#   request headers at most 60 KiB                 h11's own header-size limit (REST)
#     (max_request_headers_kb)
#   per-connection buffers (1 MiB)                 -
#   -                                              the key and its scope before any body byte is read
#   -                                              body sizes: max_message_bytes (16 MiB, REST bodies and
#                                                    gRPC messages), max_upload_bytes (models),
#                                                    max_video_bytes (/v1/localize:video)
#   -                                              frame size/pixels, max_request_pixels, queue bounds,
#                                                    per-principal fairness and quotas, deadlines
# Envoy does not buffer bodies here, so it sets no body-size limit of its own: it streams them
# and the replica answers 401/403/413 early and closes the connection.
static_resources:
  listeners:
  - name: grpc
    address: {socket_address: {address: 0.0.0.0, port_value: 50051}}
    per_connection_buffer_limit_bytes: 1048576
    filter_chains:
    - filters:
      - name: envoy.filters.network.http_connection_manager
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
          stat_prefix: grpc
          codec_type: HTTP2
          stream_idle_timeout: 300s
          request_headers_timeout: 10s
          common_http_protocol_options: {idle_timeout: 300s}
          http2_protocol_options: {max_concurrent_streams: 1000}
          route_config:
            name: grpc
            virtual_hosts:
            - name: strm
              domains: ["*"]
              routes:
              - match: {prefix: "/", grpc: {}}
                route:
                  cluster: strm_grpc
                  timeout: 0s            # streams live as long as the drive
                  retry_policy: {retry_on: "unavailable,reset,connect-failure", num_retries: 2}
          http_filters:
          - name: envoy.filters.http.router
            typed_config: {"@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router}
  - name: rest
    address: {socket_address: {address: 0.0.0.0, port_value: 8080}}
    per_connection_buffer_limit_bytes: 1048576
    filter_chains:
    - filters:
      - name: envoy.filters.network.http_connection_manager
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
          stat_prefix: rest
          codec_type: AUTO
          request_headers_timeout: 10s
          stream_idle_timeout: 30s
          max_request_headers_kb: 60
          common_http_protocol_options: {idle_timeout: 60s}
          route_config:
            name: rest
            virtual_hosts:
            - name: strm
              domains: ["*"]
              routes:
              # /metrics is for the scraper inside the deployment (it reads each replica directly), not for
              # the outside: the proxy answers it 404 (docs/security.md).
              - match: {path: "/metrics"}
                direct_response: {status: 404}
              - match: {prefix: "/"}
                route: {cluster: strm_rest, timeout: 300s}
          http_filters:
          - name: envoy.filters.http.router
            typed_config: {"@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router}
  clusters:
  - name: strm_grpc
    type: STRICT_DNS
    lb_policy: ROUND_ROBIN
    connect_timeout: 1s
    typed_extension_protocol_options:
      envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
        "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
        explicit_http_config: {http2_protocol_options: {}}
    health_checks:
    - {timeout: 1s, interval: 2s, unhealthy_threshold: 2, healthy_threshold: 1, grpc_health_check: {}}
    outlier_detection: {consecutive_5xx: 3, consecutive_gateway_failure: 2, base_ejection_time: 10s}
    load_assignment:
      cluster_name: strm_grpc
      endpoints:
      - lb_endpoints:
        - endpoint: {address: {socket_address: {address: strm-1, port_value: 50051}}}
        - endpoint: {address: {socket_address: {address: strm-2, port_value: 50051}}}
  - name: strm_rest
    type: STRICT_DNS
    lb_policy: ROUND_ROBIN
    connect_timeout: 1s
    health_checks:
    - {timeout: 1s, interval: 2s, unhealthy_threshold: 2, healthy_threshold: 1, http_health_check: {path: /readyz}}
    load_assignment:
      cluster_name: strm_rest
      endpoints:
      - lb_endpoints:
        - endpoint: {address: {socket_address: {address: strm-1, port_value: 8080}}}
        - endpoint: {address: {socket_address: {address: strm-2, port_value: 8080}}}
admin:
  address: {socket_address: {address: 127.0.0.1, port_value: 9901}}
