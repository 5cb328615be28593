"""The operator page: static files (HTML, JavaScript modules, CSS, icons), no build step, no CDN.

A package only so that its files ship in the wheel as package data and the service finds them with
``importlib.resources`` wherever it is installed (``service/operator_page.py``); nothing to import.
"""
