"""The web interface: the HTTP API (:mod:`.server`), the interactive compositing sessions
(:mod:`.editor`) and the page (``index.html``, ``app.js``, ``style.css``)."""
