// Log in without leaving the page on a wrong password, so the server's one-line reason shows.
"use strict";
document.getElementById("login").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = new URLSearchParams({password: document.getElementById("password").value});
  const r = await fetch("/login", {method: "POST", body, redirect: "manual"});
  if (r.type === "opaqueredirect" || r.ok) { location.href = "/"; return; }
  document.getElementById("login-msg").textContent = await r.text();
});
