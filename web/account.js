// Who is logged in, and a "log out" button, in the page header: only when the server runs with
// accounts (GET /api/auth/me says auth "password"); nothing at all with auth "none". The button is a
// plain form posting to /api/auth/logout, which ends the session and redirects to the login page.

async function showAccount() {
  const response = await fetch("/api/auth/me");
  if (!response.ok) return; // not logged in: the server sends browsers to the login page anyway
  const me = await response.json();
  if (me.auth !== "password" || !me.user) return;
  document.querySelector("#account-name").textContent = me.user.name;
  document.querySelector("#account").hidden = false;
}

showAccount().catch(() => {}); // a failure leaves the header as it is: the data browser still works
