// A mock OpenID provider on loopback for tests/auth_oidc.rs: discovery,
// JWKS and a token endpoint (client_credentials) signing RS256 JWTs with a
// key it generates at start. The token request's `aud`, `sub`, `tenant` and
// `roles` (comma-separated) form fields become claims, so the test asks for
// exactly the token it needs. Prints the issuer URL on its first line.
import { OAuth2Server } from 'oauth2-mock-server';

const server = new OAuth2Server();
await server.issuer.keys.generate('RS256');
server.service.on('beforeTokenSigning', (token, req) => {
  const b = req.body || {};
  if (b.sub) token.payload.sub = b.sub;
  if (b.tenant) token.payload.tenant = b.tenant;
  if (b.roles) token.payload.roles = String(b.roles).split(',');
});
await server.start(0, '127.0.0.1');
console.log(server.issuer.url);
process.stdin.resume();
process.stdin.on('end', async () => {
  await server.stop();
  process.exit(0);
});
