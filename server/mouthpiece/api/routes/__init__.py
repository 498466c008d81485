"""One router per resource: models (REST registry), health, the browser client's pages."""
