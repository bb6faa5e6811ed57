"""Static front end (HTML/JS modules, no build step), shipped as package data."""
