# buf configuration for the wire contract. `buf lint` from this directory.
version: v2
modules:
  - path: .
lint:
  use:
    - STANDARD
  except:
    # The services are named as the product names them (Localizer, ModelRegistry),
    # not with buf's "Service" suffix.
    - SERVICE_SUFFIX
breaking:
  use:
    - FILE
