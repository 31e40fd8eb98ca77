"""``python -m service``: serve the API (the same as ``tentacle serve``)."""

from service.server import main

if __name__ == "__main__":
    main()
